// The Unity components run against the stand-in (no rendering): RegistrationApplier sets
// exactly what the README says from a registration's JSON, AlarmNotice reads an alarm event.
// mono AvregComponentTests.exe (beside UnityEngine.dll, Avreg.Core.dll, Avreg.Unity.dll).
using System;
using Avreg;
using Avreg.Tests;
using Avreg.Unity;
using UnityEngine;

public static class ComponentTests
{
    const string RegistrationJson = "{\"id\": 7, \"camera_id\": 3, \"frame\": \"unity\", " +
        "\"intrinsics\": {\"fx\": 1800, \"fy\": 1800, \"cx\": 677.5, \"cy\": 490.75, \"width\": 1280, \"height\": 1024}, " +
        "\"camera\": {\"position\": {\"x\": 3.1, \"y\": 7.9, \"z\": -21.4}, " +
        "\"rotation\": {\"x\": 0.08, \"y\": 0.02, \"z\": 0.0, \"w\": 0.99659}, \"vertical_fov_deg\": 31.6, " +
        "\"horizontal_fov_deg\": 39.0, \"lens_shift\": {\"x\": -0.029296875, \"y\": -0.020751953125}}, " +
        "\"overlay\": {\"position\": {\"x\": 1.0, \"y\": 2.0, \"z\": 3.0}, " +
        "\"rotation\": {\"x\": 0.08, \"y\": 0.02, \"z\": 0.0, \"w\": 0.99659}, \"width\": 12.5, \"height\": 10.0, \"distance\": 20}, " +
        "\"residuals\": [], \"rejected_keypoints\": []}";

    public static int Main()
    {
        var t = new Runner();
        t.Run("registration_applier_sets_pose_fov_lens_shift_and_quad", () =>
        {
            var reg = Registration.From(Json.Parse(RegistrationJson));
            var applier = new RegistrationApplier { targetCamera = new Camera(), quad = new Transform() };
            applier.Apply(reg);
            var cam = applier.targetCamera;
            Check.Near(3.1, cam.transform.position.x, 1e-6, "camera x");
            Check.Near(-21.4, cam.transform.position.z, 1e-6, "camera z");
            Check.Near(0.08, cam.transform.rotation.x, 1e-6, "camera rotation x");
            Check.Near(0.99659, cam.transform.rotation.w, 1e-6, "camera rotation w");
            Check.Near(31.6, cam.fieldOfView, 1e-5, "vertical fov");
            Check.True(cam.usePhysicalProperties, "a lens shift needs a physical camera");
            Check.True(cam.gateFit == Camera.GateFitMode.Vertical, "vertical gate fit keeps the vertical fov");
            Check.Near(-0.029296875, cam.lensShift.x, 1e-7, "lens shift x");
            Check.Near(-0.020751953125, cam.lensShift.y, 1e-7, "lens shift y");
            Check.Near(1.25, cam.sensorSize.x / cam.sensorSize.y, 1e-6, "sensor aspect = photo aspect");
            Check.Near(1.0, applier.quad.position.x, 1e-6, "quad x");
            Check.Near(0.08, applier.quad.rotation.x, 1e-6, "quad rotation = camera rotation");
            Check.Near(12.5, applier.quad.localScale.x, 1e-6, "quad width");
            Check.Near(10.0, applier.quad.localScale.y, 1e-6, "quad height");
            Check.Near(1.0, applier.quad.localScale.z, 1e-6, "quad depth scale");
            // A registration without a lens shift leaves a physical camera unshifted.
            reg.Camera.LensShift = new Vec2d(0, 0);
            applier.Apply(reg);
            Check.Near(0, cam.lensShift.x, 0, "lens shift cleared");
        });
        t.Run("alarm_notice_reads_an_alarm_event", () =>
        {
            var e = new ServerEvent
            {
                Id = 41, Type = "alarm.raised",
                Data = Json.Parse("{\"id\": 5, \"asset_id\": 2, \"site_id\": 1, \"condition\": \"position_mismatch\", " +
                    "\"state\": \"active_unacknowledged\", \"priority\": \"high\", \"message\": \"Q1: SCADA reports closed\", \"action\": \"raised\"}"),
            };
            var feed = new AlarmFeed();
            AlarmNotice got = null;
            feed.onRaised.AddListener(n => got = n);
            feed.onRaised.Invoke(AlarmNotice.From(e));
            Check.True(got != null, "listener called");
            Check.Equal(5, got.AlarmId, "alarm id");
            Check.Equal(41L, got.EventId, "event id");
            Check.Equal("position_mismatch", got.Condition, "condition");
            Check.Equal("raised", got.Action, "action");
            Check.Equal("high", got.Priority, "priority");
        });
        return t.Finish();
    }
}
