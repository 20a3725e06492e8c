// Tests against a live server (tests/clients/test_unity_package.py starts one with the demo
// site loaded): the client's calls end to end, Unity's camera model against the reported
// residuals, the latest photo's 304, and an SSE stream followed through two reconnects.
using System;
using System.Collections.Generic;
using System.Globalization;
using System.Linq;
using System.Threading;
using System.Threading.Tasks;

namespace Avreg.Tests
{
    /// <summary>Wraps a transport so a test can drop the open event stream as a network would.</summary>
    public sealed class DroppableTransport : IHttpTransport
    {
        readonly IHttpTransport _inner;
        CancellationTokenSource _current;
        public DroppableTransport(IHttpTransport inner) { _inner = inner; }

        public Task<HttpResponse> SendAsync(HttpRequest request, CancellationToken cancel) { return _inner.SendAsync(request, cancel); }

        public async Task<HttpResponse> StreamAsync(HttpRequest request, Action<byte[], int> onData, CancellationToken cancel)
        {
            var link = CancellationTokenSource.CreateLinkedTokenSource(cancel);
            lock (this) _current = link;
            try { return await _inner.StreamAsync(request, onData, link.Token); }
            catch (OperationCanceledException)
            {
                if (cancel.IsCancellationRequested) throw;
                throw new TransportException("dropped by the test");
            }
            finally
            {
                lock (this) if (_current == link) _current = null;
                link.Dispose();
            }
        }

        public void Drop()
        {
            lock (this) if (_current != null) _current.Cancel();
        }
    }

    public static class LiveTests
    {
        const double ProjectionSlackPx = 0.01;

        public static void RunAll(Runner t, string baseUrl, string viewerToken, string operatorToken, int alarmId)
        {
            var viewer = new AvregClient(baseUrl, viewerToken, new HttpWebRequestTransport());
            var op = new AvregClient(baseUrl, operatorToken, new HttpWebRequestTransport());
            t.Run("live_cameras_keyset_paging", () => Paging(viewer));
            t.Run("live_problem_json_errors_name_the_field", () => Problems(viewer, baseUrl));
            t.Run("live_projection_lands_within_the_residual", () => Projection(viewer));
            t.Run("live_latest_photo_304_keeps_the_bytes", () => Photo(viewer));
            t.Run("live_alarm_teleport_and_acknowledge", () => Alarms(viewer, op, alarmId));
            t.Run("live_sse_reconnects_without_missing_an_event", () => Sse(baseUrl, operatorToken));
        }

        static async Task Paging(AvregClient c)
        {
            var first = await c.ListCamerasAsync(limit: 2);
            Check.Equal(2, first.Items.Count, "a page of 2");
            Check.True(first.NextCursor != null, "a next cursor");
            var all = await c.ListAllCamerasAsync(pageSize: 3);
            var once = await c.ListCamerasAsync(limit: 500);
            Check.Equal(null, once.NextCursor, "one page of 500 is the last");
            Check.Equal(string.Join(",", once.Items.Select(x => x.Id)), string.Join(",", all.Select(x => x.Id)), "paged = unpaged");
            Check.Equal(all.Count, all.Select(x => x.Id).Distinct().Count(), "no camera twice");
            Console.WriteLine("INFO cameras=" + all.Count);
        }

        static async Task Problems(AvregClient c, string baseUrl)
        {
            var e = await Check.ThrowsAsync<ApiException>(() => c.ListCamerasAsync(limit: 0), "limit=0");
            Check.Equal(422, e.Status, "422");
            Check.True(e.Errors.Any(x => x.Field.Contains("limit")), "names limit: " + e.Message);
            e = await Check.ThrowsAsync<ApiException>(() => c.GetRegistrationAsync(1, "mars"), "frame=mars");
            Check.Equal(422, e.Status, "422 for a bad frame");
            Check.True(e.Errors.Any(x => x.Field.Contains("frame")), "names frame: " + e.Message);
            e = await Check.ThrowsAsync<ApiException>(() => c.GetCameraAsync(987654), "no such camera");
            Check.Equal(404, e.Status, "404");
            var anon = new AvregClient(baseUrl, "not-a-token", new HttpWebRequestTransport());
            e = await Check.ThrowsAsync<ApiException>(() => anon.ListCamerasAsync(), "bad token");
            Check.Equal(401, e.Status, "401");
            e = await Check.ThrowsAsync<ApiException>(() => c.CalibrateAsync(1), "a viewer cannot calibrate");
            Check.Equal(403, e.Status, "403");
        }

        static async Task Projection(AvregClient c)
        {
            var cameras = await c.ListAllCamerasAsync();
            var scenes = new Dictionary<int, Scene>();
            int checkedPoints = 0, registered = 0, shifted = 0;
            double worstSlack = double.NegativeInfinity, worstReprojected = 0;
            foreach (var cam in cameras)
            {
                if (!cam.CurrentRegistrationId.HasValue) continue;
                registered++;
                Registration reg = await c.GetRegistrationAsync(cam.Id);
                if (Math.Abs(reg.Camera.LensShift.X) > 1e-6 || Math.Abs(reg.Camera.LensShift.Y) > 1e-6) shifted++;
                Check.Equal("unity", reg.Frame, "frame");
                Check.Equal(cam.CurrentRegistrationId.Value, reg.Id, "the current registration");
                Scene scene;
                if (!scenes.TryGetValue(cam.SiteId, out scene)) scenes[cam.SiteId] = scene = await c.GetSceneAsync(cam.SiteId, "unity");
                Check.Equal(reg.AxisMapping, scene.AxisMapping, "one axis mapping");
                var asset = scene.Assets.First(a => a.Id == cam.AssetId);
                var model = asset.ModelKeypoints.ToDictionary(k => k.Name, k => k.Position);
                foreach (var res in reg.Residuals)
                {
                    double depth;
                    Vec2d px = UnityCameraModel.ProjectToImage(reg.Camera, reg.Intrinsics.Width, reg.Intrinsics.Height, model[res.Name], out depth);
                    Check.True(depth > 0, res.Name + " is in front of the camera");
                    double fromObserved = px.DistanceTo(new Vec2d(res.X, res.Y));
                    double bound = res.Norm + ProjectionSlackPx;
                    Check.True(fromObserved <= bound, cam.Name + "/" + res.Name + ": Unity puts it " + fromObserved.ToString("F4", CultureInfo.InvariantCulture)
                        + " px from the keypoint; the residual is " + res.Norm.ToString("F4", CultureInfo.InvariantCulture));
                    worstSlack = Math.Max(worstSlack, fromObserved - res.Norm);
                    worstReprojected = Math.Max(worstReprojected, px.DistanceTo(new Vec2d(res.X + res.Dx, res.Y + res.Dy)));
                    checkedPoints++;
                }
            }
            Check.True(registered >= 2 && checkedPoints >= 8, "registered cameras " + registered + ", points " + checkedPoints);
            Check.True(shifted >= 1, "at least one camera with a lens shift");
            Console.WriteLine("INFO projection cameras=" + registered + " (lens shift: " + shifted + ") points=" + checkedPoints
                + " max(|unity-observed|-residual)=" + worstSlack.ToString("E2", CultureInfo.InvariantCulture)
                + " max|unity-reprojected|=" + worstReprojected.ToString("E2", CultureInfo.InvariantCulture) + " px");
        }

        static async Task Photo(AvregClient c)
        {
            var cam = (await c.ListAllCamerasAsync()).First();
            var a = await c.GetLatestPhotoAsync(cam.Id);
            Check.True(a.Changed && a.Bytes.Length > 100 && a.ETag != null, "the first fetch downloads the photo");
            var b = await c.GetLatestPhotoAsync(cam.Id);
            Check.True(!b.Changed, "the second answers 304");
            Check.True(ReferenceEquals(a.Bytes, b.Bytes), "the same bytes (the texture stays)");
            var t = await c.GetLatestPhotoAsync(cam.Id, maxSide: 64);
            Check.True(t.Changed && t.Bytes.Length < a.Bytes.Length, "a thumbnail is its own entry");
            Console.WriteLine("INFO photo bytes=" + a.Bytes.Length + " etag=" + a.ETag);
        }

        static async Task Alarms(AvregClient viewer, AvregClient op, int alarmId)
        {
            var open = await AvregClient.CollectAsync<Alarm>(cur => viewer.ListAlarmsAsync("active_unacknowledged", 1, cur));
            Check.True(open.Any(a => a.Id == alarmId), "the alarm is listed as active, unacknowledged");
            var tp = await viewer.GetTeleportAsync(alarmId);
            Check.Equal(alarmId, tp.AlarmId, "teleport alarm id");
            var reg = await viewer.GetRegistrationAsync(tp.CameraId);
            Check.Equal(reg.Id, tp.RegistrationId, "teleports to the camera's current registration");
            Check.Near(reg.Camera.Position.X, tp.Camera.Position.X, 1e-9, "teleport x");
            Check.Near(reg.Camera.Position.Z, tp.Camera.Position.Z, 1e-9, "teleport z");
            Check.Near(reg.Camera.Rotation.W, tp.Camera.Rotation.W, 1e-9, "teleport rotation");
            Check.Near(reg.Camera.VerticalFovDeg, tp.Camera.VerticalFovDeg, 1e-9, "teleport fov");
            if (tp.PhotoUrl != null)
            {
                var photo = await viewer.GetPhotoAsync(tp.PhotoUrl);
                Check.True(photo.Bytes.Length > 100, "the teleport's photo");
            }
            var e = await Check.ThrowsAsync<ApiException>(() => viewer.AcknowledgeAlarmAsync(alarmId), "a viewer cannot acknowledge");
            Check.Equal(403, e.Status, "403");
            var acked = await op.AcknowledgeAlarmAsync(alarmId, "from the Unity client (Mono)");
            Check.True(acked.Acknowledged, "acknowledged");
            Check.Equal("active_acknowledged", acked.State, "state");
            e = await Check.ThrowsAsync<ApiException>(() => op.AcknowledgeAlarmAsync(alarmId), "twice");
            Check.Equal(409, e.Status, "409 the second time");
            e = await Check.ThrowsAsync<ApiException>(() => op.AcknowledgeAlarmAsync(alarmId, new string('x', 2001)), "a comment too long");
            Check.True(e.Status == 422 && e.HasField("comment"), "names comment: " + e.Message);
        }

        static void Record(List<int> ids, int id)
        {
            lock (ids) ids.Add(id);
        }

        static async Task Sse(string baseUrl, string operatorToken)
        {
            var transport = new DroppableTransport(new HttpWebRequestTransport());
            var client = new AvregClient(baseUrl, operatorToken, transport);
            var cameras = (await client.ListAllCamerasAsync()).Where(x => x.CurrentRegistrationId.HasValue).ToList();
            var cam = cameras[0];
            var stream = client.Events(null, "registration.updated");
            stream.MaxConnectionSeconds = 1.5; // the server ends the first connection
            var received = new List<ServerEvent>();
            var expected = new List<int>();
            var connected = new SemaphoreSlim(0);
            var arrived = new SemaphoreSlim(0);
            stream.Connected += () => connected.Release();
            int reconnects = 0;
            string causes = "";
            stream.Reconnecting += (attempt, delay, error) => causes += (error == null ? "server-closed" : "dropped") + ";";
            Func<int, Task> publishWhileAway = async n =>
            {
                for (int i = 0; i < n; i++) Record(expected, (await client.CalibrateAsync(cam.Id)).Id);
            };
            stream.Delay = async (delay, cancel) =>
            {
                int k = Interlocked.Increment(ref reconnects);
                // Disconnected now: what is published before the next connection must come
                // through the replay, once.
                if (k == 1) { stream.MaxConnectionSeconds = null; await publishWhileAway(3); }
                if (k == 2) await publishWhileAway(2);
                await Task.Delay(TimeSpan.FromMilliseconds(20), cancel);
            };
            var stop = new CancellationTokenSource();
            var run = stream.RunAsync(ev => { lock (received) received.Add(ev); arrived.Release(); }, stop.Token);
            Func<int, Task> waitFor = async count =>
            {
                var deadline = DateTime.UtcNow.AddSeconds(20);
                while (true)
                {
                    lock (received) if (received.Count >= count) return;
                    if (DateTime.UtcNow > deadline) throw new CheckFailed("waited for " + count + " events, got " + received.Count);
                    await arrived.WaitAsync(TimeSpan.FromMilliseconds(200));
                }
            };
            Check.True(await connected.WaitAsync(TimeSpan.FromSeconds(10)), "first connection");
            Record(expected, (await client.CalibrateAsync(cam.Id)).Id); // live
            await waitFor(1);
            // The server ends the connection after max_s; three are published before the client
            // is back (in the back-off), then one more live.
            Check.True(await connected.WaitAsync(TimeSpan.FromSeconds(10)), "second connection");
            await waitFor(4);
            Record(expected, (await client.CalibrateAsync(cam.Id)).Id);
            await waitFor(5);
            transport.Drop(); // the network drops it; two are published while away
            Check.True(await connected.WaitAsync(TimeSpan.FromSeconds(10)), "third connection");
            await waitFor(7);
            await Task.Delay(300); // anything extra (a duplicate) would arrive now
            stop.Cancel();
            await run;
            List<ServerEvent> got;
            lock (received) got = received.ToList();
            // Registration ids grow in commit order, as event ids do; sorting covers a server
            // close that lands while the first calibration is still being answered.
            lock (expected) expected.Sort();
            Check.Equal(string.Join(",", expected), string.Join(",", got.Select(e => e.Data["registration_id"].AsInt())), "every registration event once, in order");
            for (int i = 1; i < got.Count; i++) Check.True(got[i].Id > got[i - 1].Id, "ids increase");
            Check.Equal(got[got.Count - 1].Id, stream.LastEventId.Value, "resumes from the last");
            Check.True(stream.Connections >= 3, "connections " + stream.Connections);
            Check.True(causes.StartsWith("server-closed;dropped;", StringComparison.Ordinal), "reconnect causes " + causes);
            Console.WriteLine("INFO sse events=" + got.Count + " connections=" + stream.Connections + " causes=" + causes);
        }
    }
}
