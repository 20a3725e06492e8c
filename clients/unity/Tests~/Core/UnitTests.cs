// Offline tests of the transport-independent core: JSON, the SSE parser, back-off, the ETag
// cache, keyset paging, problem+json, Unity's camera model.
using System;
using System.Collections.Generic;
using System.Text;
using System.Threading;
using System.Threading.Tasks;

namespace Avreg.Tests
{
    /// <summary>A scripted transport: each request goes to a handler; streams get their body
    /// from a list of chunks (or an exception).</summary>
    public sealed class FakeTransport : IHttpTransport
    {
        public readonly List<HttpRequest> Seen = new List<HttpRequest>();
        public Func<HttpRequest, HttpResponse> Handler;
        public Func<HttpRequest, Action<byte[], int>, HttpResponse> StreamHandler;

        public Task<HttpResponse> SendAsync(HttpRequest request, CancellationToken cancel)
        {
            lock (Seen) Seen.Add(request);
            return Task.FromResult(Handler(request));
        }

        public Task<HttpResponse> StreamAsync(HttpRequest request, Action<byte[], int> onData, CancellationToken cancel)
        {
            lock (Seen) Seen.Add(request);
            return Task.Run(() => StreamHandler(request, onData));
        }

        public static HttpResponse Json(int status, string json, string type = "application/json")
        {
            var r = new HttpResponse { Status = status, Body = Encoding.UTF8.GetBytes(json) };
            r.Headers["Content-Type"] = type;
            return r;
        }
    }

    public static class UnitTests
    {
        public static void RunAll(Runner t)
        {
            t.Run("json_parses_the_api_shapes", () =>
            {
                var v = Json.Parse("{\"a\": [1, -2.5e3, true, null, \"x\\u00e9\\n\\\"\"], \"b\": {\"c\": 0.1}, \"d\": \"\\ud83d\\ude00\"}");
                Check.Equal(5, v["a"].Count, "array length");
                Check.Near(-2500, v["a"][1].AsDouble(), 1e-9, "exponent");
                Check.True(v["a"][2].AsBool(), "true");
                Check.True(v["a"][3].IsNull, "null");
                Check.Equal("xé\n\"", v["a"][4].AsString(), "escapes");
                Check.Near(0.1, v["b"]["c"].AsDouble(), 1e-15, "nested");
                Check.Equal("\U0001F600", v["d"].AsString(), "surrogate pair");
                Check.True(v["missing"]["deeper"].IsNull, "missing members read as null");
                Check.Equal(0, v["missing"].Items.Count, "missing array is empty");
            });
            t.Run("json_round_trips", () =>
            {
                string text = "{\"name\":\"Q1 \\\"a\\\"\\u0001\",\"x\":0.30000000000000004,\"n\":[1,2,{\"k\":false}],\"z\":null}";
                var v = Json.Parse(text);
                Check.Equal(text, Json.Serialize(v), "serialise(parse(x)) == x");
                Check.Equal(v.ToString(), Json.Serialize(Json.Parse(v.ToString())), "stable");
            });
            t.Run("json_rejects_malformed_input", () =>
            {
                foreach (var bad in new[] { "", "{", "[1,]", "{\"a\" 1}", "01", "1.", "\"abc", "tru", "[1] 2", "{\"a\":1,}", "\"\t\"", "-", "1e" })
                    Check.Throws<JsonParseException>(() => Json.Parse(bad), "parse " + bad);
                var deep = new StringBuilder();
                for (int i = 0; i < 1000; i++) deep.Append('[');
                Check.Throws<JsonParseException>(() => Json.Parse(deep.ToString()), "depth limit");
            });
            t.Run("sse_parser_follows_the_standard", () =>
            {
                var got = new List<SseMessage>();
                var p = new SseParser();
                p.Message += got.Add;
                p.Feed("\uFEFFretry: 1500\n\n: keep-alive\n\nid: 7\nevent: alarm.raised\ndata: {\"a\":1}\n\n");
                p.Feed("data: line1\r\ndata:line2\r\n\r\n");       // CRLF, no space after the colon
                p.Feed("id: 9\rdata: cr only\r\r");                   // CR line ends
                p.Feed("id: 10\n\n");                                 // an id alone dispatches nothing
                p.Feed("event: x\ndata: half");                       // not dispatched yet
                Check.Equal(1500, p.RetryMs.Value, "retry");
                Check.Equal(3, got.Count, "three messages");
                Check.Equal("7", got[0].Id, "id");
                Check.Equal("alarm.raised", got[0].Event, "event type");
                Check.Equal("{\"a\":1}", got[0].Data, "data");
                Check.Equal("message", got[1].Event, "default type");
                Check.Equal("line1\nline2", got[1].Data, "multi-line data");
                Check.Equal("7", got[1].Id, "the id persists");
                Check.Equal("9", got[2].Id, "CR-terminated id");
                Check.Equal("cr only", got[2].Data, "CR-terminated data");
                Check.Equal("10", p.LastEventId, "id without data still sets the last id");
                p.Reset();
                p.Feed("data: after reset\n\n");
                Check.Equal(4, got.Count, "the half message was dropped by Reset");
                Check.Equal("message", got[3].Event, "the half message's type was dropped");
            });
            t.Run("sse_parser_any_chunking_gives_the_same_messages", () =>
            {
                string stream = "retry: 10\n\nid: 1\nevent: t\ndata: {\"name\":\"Schalter Ü€😀\"}\r\n\r\nid: 2\ndata: b\n\n";
                byte[] bytes = Encoding.UTF8.GetBytes(stream);
                for (int cut = 1; cut < bytes.Length; cut++)
                {
                    var got = new List<SseMessage>();
                    var p = new SseParser();
                    p.Message += got.Add;
                    var a = new byte[cut];
                    Array.Copy(bytes, a, cut);
                    var b = new byte[bytes.Length - cut];
                    Array.Copy(bytes, cut, b, 0, b.Length);
                    p.Feed(a, a.Length);
                    p.Feed(b, b.Length);
                    Check.Equal(2, got.Count, "messages when cut at " + cut);
                    Check.Equal("{\"name\":\"Schalter Ü€😀\"}", got[0].Data, "UTF-8 split at " + cut);
                    Check.Equal("2", got[1].Id, "second id at " + cut);
                }
            });
            t.Run("event_stream_backs_off_and_resumes_with_last_event_id", () => BackoffTest());
            t.Run("photo_cache_revalidates_with_etag", () => PhotoCacheTest());
            t.Run("paging_follows_next_cursor", () => PagingTest());
            t.Run("problem_json_names_the_field", () => ProblemTest());
            t.Run("unity_camera_model_matches_a_pinhole", () => CameraModelTest());
        }

        static async Task BackoffTest()
        {
            int connection = 0;
            var fake = new FakeTransport();
            fake.Handler = r => FakeTransport.Json(200, "{\"items\":[],\"last_id\":41}");
            var lastIds = new List<string>();
            fake.StreamHandler = (r, onData) =>
            {
                int n = Interlocked.Increment(ref connection);
                string h;
                lastIds.Add(r.Headers.TryGetValue("Last-Event-ID", out h) ? h : null);
                if (n <= 4) throw new TransportException("refused");
                if (n == 5)
                {
                    var chunk = Encoding.UTF8.GetBytes("id: 42\nevent: e\ndata: {}\n\nid: 43\nevent: e\ndata: {}\n\n");
                    onData(chunk, chunk.Length);
                    throw new TransportException("reset mid-body");
                }
                if (n == 6)
                {
                    // the server replays after 43, plus a duplicate the client must drop
                    var chunk = Encoding.UTF8.GetBytes("retry: 250\n\nid: 43\nevent: e\ndata: {}\n\nid: 44\nevent: e\ndata: {}\n\n");
                    onData(chunk, chunk.Length);
                    return new HttpResponse { Status = 200 };
                }
                if (n == 7) return FakeTransport.Json(503, "{\"type\":\"about:blank\",\"title\":\"Service Unavailable\",\"status\":503,\"detail\":\"db\"}", "application/problem+json");
                return FakeTransport.Json(401, "{\"type\":\"about:blank\",\"title\":\"Unauthorized\",\"status\":401,\"detail\":\"token\"}", "application/problem+json");
            };
            var client = new AvregClient("http://127.0.0.1:1", "t", fake);
            var stream = client.Events();
            var delays = new List<double>();
            stream.Delay = (d, c) => { delays.Add(d.TotalSeconds); return Task.FromResult(0); };
            stream.InitialBackoff = TimeSpan.FromSeconds(1);
            stream.MaxBackoff = TimeSpan.FromSeconds(5);
            var ids = new List<long>();
            var e = await Check.ThrowsAsync<ApiException>(() => stream.RunAsync(ev => ids.Add(ev.Id), CancellationToken.None), "401 ends the stream");
            Check.Equal(401, e.Status, "status");
            Check.Equal("42,43,44", string.Join(",", ids), "events once each, in order");
            Check.Equal("41,41,41,41,41,43,44,44", string.Join(",", lastIds), "Last-Event-ID per connection");
            // 4 failures: 1, 2, 4, capped 5; after the mid-body reset (answered): the initial
            // delay; after the clean end: the server's retry (0.25 s); after the 503: 0.25 again.
            Check.Equal("1,2,4,5,1,0.25,0.25", string.Join(",", delays.ConvertAll(d => d.ToString(System.Globalization.CultureInfo.InvariantCulture))), "delays");
            Check.Equal(44L, stream.LastEventId.Value, "last id");
        }

        static void PhotoCacheTest()
        {
            var fake = new FakeTransport();
            int version = 1;
            fake.Handler = r =>
            {
                string tag = "\"v" + version + "\"";
                string inm;
                if (r.Headers.TryGetValue("If-None-Match", out inm) && inm == tag) return new HttpResponse { Status = 304 };
                var resp = new HttpResponse { Status = 200, Body = new byte[] { (byte)version, 2, 3 } };
                resp.Headers["ETag"] = tag;
                resp.Headers["Content-Type"] = "image/jpeg";
                return resp;
            };
            var client = new AvregClient("http://127.0.0.1:1/api/v1/", "t", fake);
            var a = client.GetLatestPhotoAsync(3).Result;
            Check.True(a.Changed && a.Bytes[0] == 1, "first fetch downloads");
            Check.True(!fake.Seen[0].Headers.ContainsKey("If-None-Match"), "no validator the first time");
            var b = client.GetLatestPhotoAsync(3).Result;
            Check.True(!b.Changed && b.Bytes[0] == 1, "304 keeps the cached bytes");
            Check.Equal("\"v1\"", fake.Seen[1].Headers["If-None-Match"], "sends the ETag");
            version = 2;
            var c = client.GetLatestPhotoAsync(3).Result;
            Check.True(c.Changed && c.Bytes[0] == 2 && c.ETag == "\"v2\"", "a new photo replaces it");
            Check.Equal("http://127.0.0.1:1/api/v1/cameras/3/photos/latest", fake.Seen[2].Url, "url");
            client.Photos.Capacity = 1;
            client.GetLatestPhotoAsync(4).Result.ToString();
            Check.Equal(1, client.Photos.Count, "LRU capacity");
            fake.Handler = r => FakeTransport.Json(404, "{\"type\":\"about:blank\",\"title\":\"Not Found\",\"status\":404,\"detail\":\"no photo\"}", "application/problem+json");
            var e = Check.Throws<ApiException>(() => client.GetLatestPhotoAsync(9).Wait(), "404 throws");
            Check.Equal(404, e.Status, "404");
        }

        static void PagingTest()
        {
            var fake = new FakeTransport();
            fake.Handler = r =>
            {
                if (!r.Url.Contains("cursor=")) return FakeTransport.Json(200, "{\"items\":[{\"id\":1},{\"id\":2}],\"next_cursor\":\"2\"}");
                if (r.Url.Contains("cursor=2")) return FakeTransport.Json(200, "{\"items\":[{\"id\":3}],\"next_cursor\":\"3\"}");
                return FakeTransport.Json(200, "{\"items\":[],\"next_cursor\":null}");
            };
            var client = new AvregClient("http://h", "secret", fake);
            var all = client.ListAllCamerasAsync(siteId: 5, pageSize: 2).Result;
            Check.Equal("1,2,3", string.Join(",", all.ConvertAll(c => c.Id.ToString())), "all items in order");
            Check.Equal(3, fake.Seen.Count, "three pages");
            Check.Equal("http://h/api/v1/cameras?limit=2&site_id=5", fake.Seen[0].Url, "first page url");
            Check.Equal("http://h/api/v1/cameras?limit=2&cursor=2&site_id=5", fake.Seen[1].Url, "second page url");
            Check.Equal("Bearer secret", fake.Seen[0].Headers["Authorization"], "token auth");
            fake.Handler = r => FakeTransport.Json(200, "{\"items\":[{\"id\":1}],\"next_cursor\":\"1\"}");
            Check.Throws<InvalidOperationException>(() => client.ListAllCamerasAsync().Wait(), "a repeated cursor stops the loop");
        }

        static void ProblemTest()
        {
            var fake = new FakeTransport();
            fake.Handler = r => FakeTransport.Json(422,
                "{\"type\":\"about:blank\",\"title\":\"Unprocessable Content\",\"status\":422,\"detail\":\"invalid\",\"errors\":[{\"field\":\"f_min\",\"message\":\"must be > 0\"}]}",
                "application/problem+json");
            var client = new AvregClient("http://h", "t", fake);
            var e = Check.Throws<ApiException>(() => client.CalibrateAsync(1, new CalibrateOptions { FMin = -1 }).Wait(), "422");
            Check.Equal(422, e.Status, "status");
            Check.True(e.HasField("f_min"), "names the field");
            Check.True(e.Message.Contains("f_min") && e.Message.Contains("must be > 0"), "message names it: " + e.Message);
            Check.Equal("{\"method\":\"auto\",\"f_min\":-1}", Encoding.UTF8.GetString(fake.Seen[0].Body), "request body");
            fake.Handler = r => new HttpResponse { Status = 502, Body = Encoding.UTF8.GetBytes("<html>") };
            var g = Check.Throws<ApiException>(() => client.GetCameraAsync(1).Wait(), "a non-JSON error");
            Check.Equal(502, g.Status, "status without a problem body");
        }

        static void CameraModelTest()
        {
            // A camera at (1, 2, 3) turned 30° about y (Unity: yaw to the right).
            double a = 30 * Math.PI / 180;
            var cam = new PosedCamera
            {
                Position = new Vec3d(1, 2, 3), Rotation = new Quatd(0, Math.Sin(a / 2), 0, Math.Cos(a / 2)),
                VerticalFovDeg = 60, LensShift = new Vec2d(0, 0),
            };
            // A point 10 m straight ahead lands on the image centre.
            var ahead = cam.Position + 10 * new Vec3d(Math.Sin(a), 0, Math.Cos(a));
            double depth;
            var px = UnityCameraModel.ProjectToImage(cam, 640, 480, ahead, out depth);
            Check.Near(320, px.X, 1e-9, "centre x");
            Check.Near(240, px.Y, 1e-9, "centre y");
            Check.Near(10, depth, 1e-9, "depth");
            // 1 m up at 10 m: f = 240 / tan(30°) px per unit of y/z, image y goes up the screen.
            var up = ahead + new Vec3d(0, 1, 0);
            px = UnityCameraModel.ProjectToImage(cam, 640, 480, up, out depth);
            Check.Near(240 - 24 / Math.Tan(Math.PI / 6), px.Y, 1e-9, "up is towards the top of the image");
            // Lens shift (DESIGN §4): lens_shift = {−(cx − w/2)/w, (cy − h/2)/h} moves the
            // principal point to (cx, cy).
            cam.LensShift = new Vec2d(-(330.0 - 320) / 640, (250.0 - 240) / 480);
            px = UnityCameraModel.ProjectToImage(cam, 640, 480, ahead, out depth);
            Check.Near(330, px.X, 1e-9, "shifted cx");
            Check.Near(250, px.Y, 1e-9, "shifted cy");
            // Behind the camera: negative depth.
            UnityCameraModel.ProjectToImage(cam, 640, 480, cam.Position - ahead + cam.Position, out depth);
            Check.True(depth < 0, "behind");
            // d_av is 0 for the overlay's own pixels seen from the camera, and a point on the
            // overlay at the image centre is the overlay's position.
            var overlay = new PosedOverlay { Position = ahead, Rotation = cam.Rotation, Width = 2 * 10 * Math.Tan(Math.PI / 6) * 640 / 480, Height = 2 * 10 * Math.Tan(Math.PI / 6) };
            cam.LensShift = new Vec2d(0, 0);
            var onQuad = UnityCameraModel.PixelOnOverlay(overlay, 640, 480, 100, 50);
            px = UnityCameraModel.ProjectToImage(cam, 640, 480, onQuad, out depth);
            Check.Near(100, px.X, 1e-9, "overlay pixel x reprojects");
            Check.Near(50, px.Y, 1e-9, "overlay pixel y reprojects");
            double dav = UnityCameraModel.DAv(cam, 640, 480, new List<Vec3d> { onQuad, up }, new List<Vec3d> { onQuad, up + new Vec3d(0, 0, 0) });
            Check.Near(0, dav, 1e-9, "d_av of coinciding points");
            // Parallax: a model point 5 m behind the overlay, seen from 2 m to the side.
            var model = cam.Position + 15 * new Vec3d(Math.Sin(a), 0, Math.Cos(a));
            var viewer = new PosedCamera { Position = cam.Position + new Vec3d(2, 0, 0), Rotation = cam.Rotation, VerticalFovDeg = 60 };
            double d = UnityCameraModel.DAv(viewer, 640, 480, new List<Vec3d> { model }, new List<Vec3d> { ahead });
            Check.True(d > 1, "parallax moves them apart: " + d);
        }
    }
}
