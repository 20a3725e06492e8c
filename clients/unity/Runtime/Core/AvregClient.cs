// The API client: token auth, base URL, JSON types, keyset paging, problem+json errors as
// ApiException. Every call is one request through the IHttpTransport; under Unity the
// awaits resume on the main thread (Unity's SynchronizationContext), so components may touch
// the scene after an await.
using System;
using System.Collections.Generic;
using System.Globalization;
using System.Text;
using System.Threading;
using System.Threading.Tasks;

namespace Avreg
{
    public sealed class CalibrateOptions
    {
        public string Method = "auto";   // "auto" | "ternary" (paper 001 Algorithm 1)
        public double? FMin, FMax, Epsilon, OverlayWidth;
        public int? MaxIterations;

        public JsonValue ToJson()
        {
            var o = JsonValue.NewObject().Set("method", Method);
            if (FMin.HasValue) o.Set("f_min", FMin.Value);
            if (FMax.HasValue) o.Set("f_max", FMax.Value);
            if (Epsilon.HasValue) o.Set("epsilon", Epsilon.Value);
            if (OverlayWidth.HasValue) o.Set("overlay_width", OverlayWidth.Value);
            if (MaxIterations.HasValue) o.Set("max_iterations", MaxIterations.Value);
            return o;
        }
    }

    public sealed class AvregClient
    {
        public readonly string BaseUrl;   // e.g. http://127.0.0.1:8000/api/v1
        public readonly IHttpTransport Transport;
        public readonly PhotoCache Photos = new PhotoCache();
        string _token;

        /// <param name="baseUrl">the API root, with or without /api/v1</param>
        /// <param name="token">a bearer token (`flask --app wsgi tokens create --role viewer`)</param>
        public AvregClient(string baseUrl, string token, IHttpTransport transport)
        {
            if (string.IsNullOrEmpty(baseUrl)) throw new ArgumentException("baseUrl is required", "baseUrl");
            if (transport == null) throw new ArgumentNullException("transport");
            baseUrl = baseUrl.TrimEnd('/');
            if (!baseUrl.EndsWith("/api/v1", StringComparison.Ordinal)) baseUrl += "/api/v1";
            BaseUrl = baseUrl;
            Transport = transport;
            _token = token;
        }

        public string Token { set { _token = value; } }

        public static string Query(params object[] pairs)
        {
            var sb = new StringBuilder();
            for (int i = 0; i + 1 < pairs.Length; i += 2)
            {
                if (pairs[i + 1] == null) continue;
                sb.Append(sb.Length == 0 ? '?' : '&');
                sb.Append(Uri.EscapeDataString(pairs[i].ToString())).Append('=');
                string v = pairs[i + 1] is IFormattable
                    ? ((IFormattable)pairs[i + 1]).ToString(null, CultureInfo.InvariantCulture)
                    : pairs[i + 1].ToString();
                if (pairs[i + 1] is bool) v = v.ToLowerInvariant();
                sb.Append(Uri.EscapeDataString(v));
            }
            return sb.ToString();
        }

        public string Url(string path)
        {
            if (path.StartsWith("http://", StringComparison.Ordinal) || path.StartsWith("https://", StringComparison.Ordinal)) return path;
            if (path.StartsWith("/api/v1/", StringComparison.Ordinal)) path = path.Substring(7);
            return BaseUrl + (path.StartsWith("/", StringComparison.Ordinal) ? path : "/" + path);
        }

        public HttpRequest NewRequest(string method, string path)
        {
            var r = new HttpRequest { Method = method, Url = Url(path) };
            if (!string.IsNullOrEmpty(_token)) r.Headers["Authorization"] = "Bearer " + _token;
            r.Headers["Accept"] = "application/json, application/problem+json";
            return r;
        }

        /// <summary>One JSON request; a non-2xx answer throws its ApiException.</summary>
        public async Task<JsonValue> SendJsonAsync(string method, string path, JsonValue body = null,
            CancellationToken cancel = default(CancellationToken))
        {
            var request = NewRequest(method, path);
            if (body != null)
            {
                request.Body = Encoding.UTF8.GetBytes(Json.Serialize(body));
                request.ContentType = "application/json";
            }
            var response = await Transport.SendAsync(request, cancel);
            if (!response.IsSuccess) throw ApiException.FromResponse(response);
            return response.Body.Length == 0 ? JsonValue.Null : Json.Parse(response.Body);
        }

        public Task<JsonValue> GetJsonAsync(string path, CancellationToken cancel = default(CancellationToken))
        {
            return SendJsonAsync("GET", path, null, cancel);
        }

        // ---- keyset paging -------------------------------------------------------------

        /// <summary>Follow `next_cursor` from the first page to the last (at most maxPages).</summary>
        public static async Task<List<T>> CollectAsync<T>(Func<string, Task<Page<T>>> fetchPage, int maxPages = 10000)
        {
            var all = new List<T>();
            string cursor = null;
            var seen = new HashSet<string>(StringComparer.Ordinal);
            for (int i = 0; i < maxPages; i++)
            {
                var page = await fetchPage(cursor);
                all.AddRange(page.Items);
                if (page.NextCursor == null) return all;
                if (!seen.Add(page.NextCursor)) throw new InvalidOperationException("the server repeated cursor " + page.NextCursor);
                cursor = page.NextCursor;
            }
            throw new InvalidOperationException("more than " + maxPages + " pages");
        }

        // ---- cameras, registrations, photos --------------------------------------------

        public async Task<Page<CameraInfo>> ListCamerasAsync(int? limit = null, string cursor = null,
            int? siteId = null, int? assetId = null, CancellationToken cancel = default(CancellationToken))
        {
            var v = await GetJsonAsync("/cameras" + Query("limit", limit, "cursor", cursor, "site_id", siteId, "asset_id", assetId), cancel);
            return Page<CameraInfo>.From(v, CameraInfo.From);
        }

        public Task<List<CameraInfo>> ListAllCamerasAsync(int? siteId = null, int pageSize = 100)
        {
            return CollectAsync<CameraInfo>(c => ListCamerasAsync(pageSize, c, siteId));
        }

        public async Task<CameraInfo> GetCameraAsync(int cameraId, CancellationToken cancel = default(CancellationToken))
        {
            return CameraInfo.From(await GetJsonAsync("/cameras/" + cameraId.ToString(CultureInfo.InvariantCulture), cancel));
        }

        /// <summary>The camera's current registration, posed in <paramref name="frame"/>
        /// (unity by default: ready for SetPositionAndRotation).</summary>
        public async Task<Registration> GetRegistrationAsync(int cameraId, string frame = "unity",
            CancellationToken cancel = default(CancellationToken))
        {
            var v = await GetJsonAsync("/cameras/" + cameraId.ToString(CultureInfo.InvariantCulture) + "/registration" + Query("frame", frame), cancel);
            return Registration.From(v);
        }

        /// <summary>POST /cameras/{id}/calibrate (operator role): the new current registration.</summary>
        public async Task<Registration> CalibrateAsync(int cameraId, CalibrateOptions options = null, string frame = "unity",
            CancellationToken cancel = default(CancellationToken))
        {
            var body = (options ?? new CalibrateOptions()).ToJson();
            var v = await SendJsonAsync("POST", "/cameras/" + cameraId.ToString(CultureInfo.InvariantCulture) + "/calibrate" + Query("frame", frame), body, cancel);
            return Registration.From(v);
        }

        public async Task<List<Keypoint>> GetKeypointsAsync(int cameraId, CancellationToken cancel = default(CancellationToken))
        {
            var v = await GetJsonAsync("/cameras/" + cameraId.ToString(CultureInfo.InvariantCulture) + "/keypoints", cancel);
            var list = new List<Keypoint>();
            foreach (var k in v["items"].Items) list.Add(Keypoint.From(k));
            return list;
        }

        public async Task<Scene> GetSceneAsync(int siteId, string frame = "unity", CancellationToken cancel = default(CancellationToken))
        {
            return Scene.From(await GetJsonAsync("/sites/" + siteId.ToString(CultureInfo.InvariantCulture) + "/scene" + Query("frame", frame), cancel));
        }

        /// <summary>The camera's newest photo, revalidated by ETag: after a 304 the result
        /// holds the cached bytes and Changed is false (keep the texture).</summary>
        public Task<PhotoResult> GetLatestPhotoAsync(int cameraId, int? maxSide = null, CancellationToken cancel = default(CancellationToken))
        {
            return GetPhotoAsync("/cameras/" + cameraId.ToString(CultureInfo.InvariantCulture) + "/photos/latest" + Query("max_side", maxSide), cancel);
        }

        /// <summary>Any photo URL of the API (e.g. a teleport's photo_url), through the cache.</summary>
        public async Task<PhotoResult> GetPhotoAsync(string pathOrUrl, CancellationToken cancel = default(CancellationToken))
        {
            var request = NewRequest("GET", pathOrUrl);
            request.Headers["Accept"] = "image/*, application/problem+json";
            string etag = Photos.ETagFor(request.Url);
            if (etag != null) request.Headers["If-None-Match"] = etag;
            var response = await Transport.SendAsync(request, cancel);
            return Photos.Resolve(request.Url, response);
        }

        // ---- alarms ----------------------------------------------------------------------

        /// <param name="state">e.g. "active_unacknowledged" or "open" (comma-separated, OR-ed)</param>
        public async Task<Page<Alarm>> ListAlarmsAsync(string state = null, int? limit = null, string cursor = null,
            int? siteId = null, CancellationToken cancel = default(CancellationToken))
        {
            var v = await GetJsonAsync("/alarms" + Query("state", state, "limit", limit, "cursor", cursor, "site_id", siteId), cancel);
            return Page<Alarm>.From(v, Alarm.From);
        }

        public async Task<Alarm> GetAlarmAsync(int alarmId, CancellationToken cancel = default(CancellationToken))
        {
            return Alarm.From(await GetJsonAsync("/alarms/" + alarmId.ToString(CultureInfo.InvariantCulture), cancel));
        }

        /// <summary>POST /alarms/{id}/acknowledge (operator role); 409 if it already is.</summary>
        public async Task<Alarm> AcknowledgeAlarmAsync(int alarmId, string comment = null, CancellationToken cancel = default(CancellationToken))
        {
            var body = JsonValue.NewObject();
            if (comment != null) body.Set("comment", comment);
            return Alarm.From(await SendJsonAsync("POST", "/alarms/" + alarmId.ToString(CultureInfo.InvariantCulture) + "/acknowledge", body, cancel));
        }

        /// <summary>Where to put the VR camera for an alarm (the asset's best registered camera).</summary>
        public async Task<Teleport> GetTeleportAsync(int alarmId, string frame = "unity", CancellationToken cancel = default(CancellationToken))
        {
            return Teleport.From(await GetJsonAsync("/alarms/" + alarmId.ToString(CultureInfo.InvariantCulture) + "/teleport" + Query("frame", frame), cancel));
        }

        // ---- events ----------------------------------------------------------------------

        /// <summary>A stream of the durable event log from after <paramref name="lastEventId"/>
        /// (null: from now). Run it with EventStream.RunAsync.</summary>
        public EventStream Events(long? lastEventId = null, string types = null)
        {
            return new EventStream(this, lastEventId) { Types = types };
        }

        /// <summary>The newest event id now (GET /events?wait=0): where "from now" starts.</summary>
        public async Task<long> GetLatestEventIdAsync(CancellationToken cancel = default(CancellationToken))
        {
            var v = await GetJsonAsync("/events" + Query("wait", 0, "limit", 1), cancel);
            return v["last_id"].AsLong();
        }

        internal HttpRequest BuildStreamRequest(long? lastEventId, string types, double? maxSeconds)
        {
            var r = NewRequest("GET", "/events/stream" + Query("types", types, "max_s", maxSeconds));
            r.Headers["Accept"] = "text/event-stream";
            r.Headers["Cache-Control"] = "no-cache";
            if (lastEventId.HasValue) r.Headers["Last-Event-ID"] = lastEventId.Value.ToString(CultureInfo.InvariantCulture);
            r.TimeoutSeconds = 0;
            return r;
        }
    }
}
