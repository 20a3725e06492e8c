// mono AvregCoreTests.exe bench <live options> --cycles N --photos N: the figures behind
// bench/unity_client.py, printed as "BENCH key value" lines.
using System;
using System.Collections.Generic;
using System.Diagnostics;
using System.Globalization;
using System.Linq;
using System.Threading;
using System.Threading.Tasks;

namespace Avreg.Tests
{
    public static class Bench
    {
        static void Put(string key, double value)
        {
            Console.WriteLine("BENCH " + key + " " + value.ToString("R", CultureInfo.InvariantCulture));
        }

        static double Percentile(List<double> xs, double q)
        {
            var s = xs.OrderBy(x => x).ToList();
            if (s.Count == 0) return double.NaN;
            int i = (int)Math.Ceiling(q * s.Count) - 1;
            return s[Math.Max(0, Math.Min(s.Count - 1, i))];
        }

        public static async Task Run(string baseUrl, string viewerToken, string operatorToken, int cycles, int photos)
        {
            var viewer = new AvregClient(baseUrl, viewerToken, new HttpWebRequestTransport());
            await Projection(viewer);
            await Photos(viewer, photos);
            await Stream(baseUrl, operatorToken, cycles);
        }

        static async Task Projection(AvregClient c)
        {
            var cpu = Process.GetCurrentProcess().TotalProcessorTime;
            int points = 0, cameras = 0, shifted = 0;
            double worstReprojected = 0, worstSlack = double.NegativeInfinity, worstResidual = 0;
            foreach (var cam in await c.ListAllCamerasAsync())
            {
                if (!cam.CurrentRegistrationId.HasValue) continue;
                cameras++;
                var reg = await c.GetRegistrationAsync(cam.Id);
                if (reg.Camera.LensShift.X != 0 || reg.Camera.LensShift.Y != 0) shifted++;
                var scene = await c.GetSceneAsync(cam.SiteId);
                var model = scene.Assets.First(a => a.Id == cam.AssetId).ModelKeypoints.ToDictionary(k => k.Name, k => k.Position);
                foreach (var r in reg.Residuals)
                {
                    double depth;
                    var px = UnityCameraModel.ProjectToImage(reg.Camera, reg.Intrinsics.Width, reg.Intrinsics.Height, model[r.Name], out depth);
                    worstReprojected = Math.Max(worstReprojected, px.DistanceTo(new Vec2d(r.X + r.Dx, r.Y + r.Dy)));
                    worstSlack = Math.Max(worstSlack, px.DistanceTo(new Vec2d(r.X, r.Y)) - r.Norm);
                    worstResidual = Math.Max(worstResidual, r.Norm);
                    points++;
                }
            }
            Put("projection.cameras", cameras);
            Put("projection.shifted", shifted);
            Put("projection.points", points);
            Put("projection.max_vs_reprojected_px", worstReprojected);
            Put("projection.max_over_residual_px", worstSlack);
            Put("projection.max_residual_px", worstResidual);
        }

        static async Task Photos(AvregClient c, int rounds)
        {
            var cam = (await c.ListAllCamerasAsync()).First();
            var full = new List<double>();
            var revalidate = new List<double>();
            long bytes = 0;
            var sw = new Stopwatch();
            for (int i = 0; i < rounds; i++)
            {
                c.Photos.Clear();
                sw.Restart();
                var a = await c.GetLatestPhotoAsync(cam.Id);
                full.Add(sw.Elapsed.TotalMilliseconds);
                bytes = a.Bytes.Length;
                sw.Restart();
                var b = await c.GetLatestPhotoAsync(cam.Id);
                revalidate.Add(sw.Elapsed.TotalMilliseconds);
                if (b.Changed) throw new CheckFailed("expected a 304");
            }
            Put("photo.rounds", rounds);
            Put("photo.bytes", bytes);
            Put("photo.full_p50_ms", Percentile(full, 0.5));
            Put("photo.full_p95_ms", Percentile(full, 0.95));
            Put("photo.304_p50_ms", Percentile(revalidate, 0.5));
            Put("photo.304_p95_ms", Percentile(revalidate, 0.95));
        }

        static async Task Stream(string baseUrl, string operatorToken, int cycles)
        {
            const int awayPerCycle = 3;
            var transport = new DroppableTransport(new HttpWebRequestTransport());
            var client = new AvregClient(baseUrl, operatorToken, transport);
            var cam = (await client.ListAllCamerasAsync()).First(x => x.CurrentRegistrationId.HasValue);
            var stream = client.Events(null, "registration.updated");
            var received = new List<ServerEvent>();
            var expected = new List<int>();
            var connected = new SemaphoreSlim(0);
            var arrived = new SemaphoreSlim(0);
            var replay = new List<double>();
            var publishedAt = new Stopwatch();
            stream.Connected += () => connected.Release();
            stream.Delay = async (delay, cancel) =>
            {
                for (int i = 0; i < awayPerCycle; i++)
                {
                    int id = (await client.CalibrateAsync(cam.Id)).Id;
                    lock (expected) expected.Add(id);
                }
                publishedAt.Restart(); // from here the client reconnects and gets the replay
            };
            var stop = new CancellationTokenSource();
            var run = stream.RunAsync(ev => { lock (received) received.Add(ev); arrived.Release(); }, stop.Token);
            Func<int, Task> waitFor = async count =>
            {
                var deadline = DateTime.UtcNow.AddSeconds(30);
                while (true)
                {
                    lock (received) if (received.Count >= count) return;
                    if (DateTime.UtcNow > deadline) return; // counted as missing below
                    await arrived.WaitAsync(TimeSpan.FromMilliseconds(100));
                }
            };
            if (!await connected.WaitAsync(TimeSpan.FromSeconds(10))) throw new CheckFailed("no first connection");
            int first = (await client.CalibrateAsync(cam.Id)).Id;
            lock (expected) expected.Add(first);
            await waitFor(1);
            for (int k = 0; k < cycles; k++)
            {
                int target;
                transport.Drop();
                if (!await connected.WaitAsync(TimeSpan.FromSeconds(30))) throw new CheckFailed("no reconnect");
                lock (expected) target = expected.Count;
                await waitFor(target);
                replay.Add(publishedAt.Elapsed.TotalMilliseconds);
                int live = (await client.CalibrateAsync(cam.Id)).Id;
                lock (expected) { expected.Add(live); target = expected.Count; }
                await waitFor(target);
            }
            await Task.Delay(500);
            stop.Cancel();
            await run;
            List<int> got;
            lock (received) got = received.Select(e => e.Data["registration_id"].AsInt()).ToList();
            expected.Sort(); // registration ids grow in commit order, as event ids do
            int missed = expected.Except(got).Count();
            int duplicated = got.Count - got.Distinct().Count();
            bool inOrder = got.SequenceEqual(expected);
            Put("sse.cycles", cycles);
            Put("sse.expected", expected.Count);
            Put("sse.received", got.Count);
            Put("sse.missed", missed);
            Put("sse.duplicated", duplicated);
            Put("sse.in_order", inOrder ? 1 : 0);
            Put("sse.connections", stream.Connections);
            Put("sse.replay_p50_ms", Percentile(replay, 0.5));
            Put("sse.replay_max_ms", Percentile(replay, 1.0));
        }
    }
}
