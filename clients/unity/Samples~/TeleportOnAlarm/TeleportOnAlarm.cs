// Sample: when an alarm is raised, teleport the VR camera to the affected asset's best
// registered camera and show its latest photo on the Quad (paper 001 §5.3's workflow).
// Scene: an AvregConnection, an AlarmFeed, a RegistrationApplier (Camera + Quad) and a
// PhotoOverlay on the Quad; drag them onto this component.
using System.Threading.Tasks;
using UnityEngine;
using Avreg;
using Avreg.Unity;

public sealed class TeleportOnAlarm : MonoBehaviour
{
    public AvregConnection connection;
    public AlarmFeed feed;
    public RegistrationApplier applier;
    public PhotoOverlay overlay;

    [Tooltip("Acknowledge the alarm once there (needs an operator token)")]
    public bool acknowledge = false;

    void OnEnable() { feed.onRaised.AddListener(OnRaised); }
    void OnDisable() { feed.onRaised.RemoveListener(OnRaised); }

    void OnRaised(AlarmNotice notice)
    {
        Go(notice).ContinueWith(t => Debug.LogException(t.Exception.GetBaseException()),
            TaskContinuationOptions.OnlyOnFaulted);
    }

    async Task Go(AlarmNotice notice)
    {
        Teleport teleport = await connection.Client.GetTeleportAsync(notice.AlarmId, "unity");
        applier.Apply(teleport);                 // on the main thread: Unity's context resumes here
        if (overlay != null) overlay.Show(teleport.CameraId);
        Debug.Log("alarm " + notice.AlarmId + " (" + notice.Message + "): at camera " + teleport.CameraId);
        if (acknowledge) await connection.Client.AcknowledgeAlarmAsync(notice.AlarmId, "seen in VR");
    }
}
