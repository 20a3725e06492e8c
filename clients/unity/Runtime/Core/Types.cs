// The API's JSON types (DESIGN §6, /api/v1/openapi.json), read from JsonValue by hand so the
// core needs no reflection-based serialiser. Each type keeps its JSON in `Raw` for fields this
// package does not model yet.
using System;
using System.Collections.Generic;
using System.Globalization;

namespace Avreg
{
    /// <summary>A point or direction in the answer's frame (Unity: left-handed, y up, metres).</summary>
    public struct Vec3d
    {
        public double X, Y, Z;
        public Vec3d(double x, double y, double z) { X = x; Y = y; Z = z; }
        public static Vec3d From(JsonValue v) { return new Vec3d(v["x"].AsDouble(), v["y"].AsDouble(), v["z"].AsDouble()); }
        public static Vec3d operator +(Vec3d a, Vec3d b) { return new Vec3d(a.X + b.X, a.Y + b.Y, a.Z + b.Z); }
        public static Vec3d operator -(Vec3d a, Vec3d b) { return new Vec3d(a.X - b.X, a.Y - b.Y, a.Z - b.Z); }
        public static Vec3d operator *(double s, Vec3d a) { return new Vec3d(s * a.X, s * a.Y, s * a.Z); }
        public double Dot(Vec3d b) { return X * b.X + Y * b.Y + Z * b.Z; }
        public double Length { get { return Math.Sqrt(Dot(this)); } }
        public override string ToString() { return "(" + F(X) + ", " + F(Y) + ", " + F(Z) + ")"; }
        internal static string F(double v) { return v.ToString("R", CultureInfo.InvariantCulture); }
    }

    public struct Vec2d
    {
        public double X, Y;
        public Vec2d(double x, double y) { X = x; Y = y; }
        public static Vec2d From(JsonValue v) { return new Vec2d(v["x"].AsDouble(0), v["y"].AsDouble(0)); }
        public double DistanceTo(Vec2d o) { double dx = X - o.X, dy = Y - o.Y; return Math.Sqrt(dx * dx + dy * dy); }
        public override string ToString() { return "(" + Vec3d.F(X) + ", " + Vec3d.F(Y) + ")"; }
    }

    /// <summary>A unit quaternion in Unity's order {x, y, z, w}.</summary>
    public struct Quatd
    {
        public double X, Y, Z, W;
        public Quatd(double x, double y, double z, double w) { X = x; Y = y; Z = z; W = w; }
        public static Quatd From(JsonValue v) { return new Quatd(v["x"].AsDouble(), v["y"].AsDouble(), v["z"].AsDouble(), v["w"].AsDouble()); }
        public static readonly Quatd Identity = new Quatd(0, 0, 0, 1);

        /// <summary>q · v · q⁻¹, as Unity's <c>Quaternion * Vector3</c>.</summary>
        public Vec3d Rotate(Vec3d v)
        {
            // v' = v + 2w(u × v) + 2u × (u × v), u = (x, y, z)
            double cx = Y * v.Z - Z * v.Y, cy = Z * v.X - X * v.Z, cz = X * v.Y - Y * v.X;
            double ccx = Y * cz - Z * cy, ccy = Z * cx - X * cz, ccz = X * cy - Y * cx;
            return new Vec3d(v.X + 2 * (W * cx + ccx), v.Y + 2 * (W * cy + ccy), v.Z + 2 * (W * cz + ccz));
        }

        public Quatd Inverse
        {
            get
            {
                double n = X * X + Y * Y + Z * Z + W * W;
                return new Quatd(-X / n, -Y / n, -Z / n, W / n);
            }
        }
    }

    public sealed class Intrinsics
    {
        public double Fx, Fy, Cx, Cy;
        public int Width, Height;
        public static Intrinsics From(JsonValue v)
        {
            return new Intrinsics
            {
                Fx = v["fx"].AsDouble(), Fy = v["fy"].AsDouble(), Cx = v["cx"].AsDouble(), Cy = v["cy"].AsDouble(),
                Width = v["width"].AsInt(), Height = v["height"].AsInt(),
            };
        }
    }

    /// <summary>Where to put a Unity Camera: SetPositionAndRotation(Position, Rotation),
    /// fieldOfView = VerticalFovDeg, and LensShift on a physical camera (DESIGN §4).</summary>
    public sealed class PosedCamera
    {
        public Vec3d Position;
        public Quatd Rotation;
        public double VerticalFovDeg, HorizontalFovDeg;
        public Vec2d LensShift;
        public static PosedCamera From(JsonValue v)
        {
            return new PosedCamera
            {
                Position = Vec3d.From(v["position"]), Rotation = Quatd.From(v["rotation"]),
                VerticalFovDeg = v["vertical_fov_deg"].AsDouble(), HorizontalFovDeg = v["horizontal_fov_deg"].AsDouble(),
                LensShift = Vec2d.From(v["lens_shift"]),
            };
        }
    }

    /// <summary>The photo's rectangle: a Quad at Position/Rotation scaled (Width, Height, 1);
    /// the photo's top-left corner is the Quad's local (−½, +½).</summary>
    public sealed class PosedOverlay
    {
        public Vec3d Position;
        public Quatd Rotation;
        public double Width, Height, Distance;
        public static PosedOverlay From(JsonValue v)
        {
            return new PosedOverlay
            {
                Position = Vec3d.From(v["position"]), Rotation = Quatd.From(v["rotation"]),
                Width = v["width"].AsDouble(), Height = v["height"].AsDouble(), Distance = v["distance"].AsDouble(),
            };
        }
    }

    public sealed class Residual
    {
        public string Name;
        public double X, Y, Dx, Dy;
        public bool Rejected;
        /// <summary>‖(dx, dy)‖, px: reprojected − observed.</summary>
        public double Norm { get { return Math.Sqrt(Dx * Dx + Dy * Dy); } }
        public static Residual From(JsonValue v)
        {
            return new Residual
            {
                Name = v["name"].AsString(), X = v["x"].AsDouble(), Y = v["y"].AsDouble(),
                Dx = v["dx"].AsDouble(), Dy = v["dy"].AsDouble(), Rejected = v["rejected"].AsBool(),
            };
        }
    }

    public sealed class Registration
    {
        public int Id, CameraId, NKeypoints, NInliers;
        public string Method, Frame, AxisMapping, CreatedAt;
        public double FocalLengthScale, DPnp, ExPct, EyPct, ElapsedMs;
        public Intrinsics Intrinsics;
        public PosedCamera Camera;
        public PosedOverlay Overlay;
        public List<Residual> Residuals = new List<Residual>();
        public List<string> RejectedKeypoints = new List<string>();
        public JsonValue Raw;

        public static Registration From(JsonValue v)
        {
            var r = new Registration
            {
                Id = v["id"].AsInt(), CameraId = v["camera_id"].AsInt(), NKeypoints = v["n_keypoints"].AsInt(),
                NInliers = v["n_inliers"].AsInt(), Method = v["method"].AsString(), Frame = v["frame"].AsString(),
                AxisMapping = v["axis_mapping"].AsString(), CreatedAt = v["created_at"].AsString(),
                FocalLengthScale = v["focal_length_scale"].AsDouble(), DPnp = v["d_pnp"].AsDouble(),
                ExPct = v["ex_pct"].AsDouble(), EyPct = v["ey_pct"].AsDouble(), ElapsedMs = v["elapsed_ms"].AsDouble(),
                Intrinsics = Intrinsics.From(v["intrinsics"]), Camera = PosedCamera.From(v["camera"]),
                Overlay = PosedOverlay.From(v["overlay"]), Raw = v,
            };
            foreach (var item in v["residuals"].Items) r.Residuals.Add(Residual.From(item));
            foreach (var item in v["rejected_keypoints"].Items) r.RejectedKeypoints.Add(item.AsString());
            return r;
        }
    }

    public sealed class CameraInfo
    {
        public int Id, AssetId, SiteId, Width, Height, NKeypoints;
        public int? CurrentRegistrationId;
        public string Name, Mode, Device, Preset, CreatedAt;
        public double DavThresholdPx;
        public JsonValue Raw;
        public static CameraInfo From(JsonValue v)
        {
            return new CameraInfo
            {
                Id = v["id"].AsInt(), AssetId = v["asset_id"].AsInt(), SiteId = v["site_id"].AsInt(),
                Width = v["width"].AsInt(), Height = v["height"].AsInt(), NKeypoints = v["n_keypoints"].AsInt(),
                CurrentRegistrationId = v["current_registration_id"].AsNullableInt(), Name = v["name"].AsString(),
                Mode = v["mode"].AsString(), Device = v["device"].AsString(), Preset = v["preset"].AsString(),
                CreatedAt = v["created_at"].AsString(), DavThresholdPx = v["dav_threshold_px"].AsDouble(), Raw = v,
            };
        }
    }

    public sealed class Keypoint
    {
        public string Name;
        public double X, Y;
        public static Keypoint From(JsonValue v) { return new Keypoint { Name = v["name"].AsString(), X = v["x"].AsDouble(), Y = v["y"].AsDouble() }; }
    }

    public sealed class ModelKeypoint
    {
        public string Name;
        public Vec3d Position;
        public static ModelKeypoint From(JsonValue v)
        {
            return new ModelKeypoint { Name = v["name"].AsString(), Position = new Vec3d(v["x"].AsDouble(), v["y"].AsDouble(), v["z"].AsDouble()) };
        }
    }

    public sealed class SceneAsset
    {
        public int Id;
        public string Name, Kind, ScadaTag;
        public List<ModelKeypoint> ModelKeypoints = new List<ModelKeypoint>();
    }

    /// <summary>GET /sites/{id}/scene: model keypoints (in the requested frame) and cameras.</summary>
    public sealed class Scene
    {
        public int SiteId;
        public string Name, Frame, AxisMapping;
        public List<SceneAsset> Assets = new List<SceneAsset>();
        public JsonValue Raw;
        public static Scene From(JsonValue v)
        {
            var s = new Scene { SiteId = v["site_id"].AsInt(), Name = v["name"].AsString(), Frame = v["frame"].AsString(), AxisMapping = v["axis_mapping"].AsString(), Raw = v };
            foreach (var a in v["assets"].Items)
            {
                var asset = new SceneAsset { Id = a["id"].AsInt(), Name = a["name"].AsString(), Kind = a["kind"].AsString(), ScadaTag = a["scada_tag"].AsString() };
                foreach (var k in a["model_keypoints"].Items) asset.ModelKeypoints.Add(ModelKeypoint.From(k));
                s.Assets.Add(asset);
            }
            return s;
        }
    }

    public sealed class Alarm
    {
        public int Id, AssetId, SiteId, Severity;
        public string Condition, Message, State, Priority, RaisedAt, AcknowledgedBy;
        public bool Active, Acknowledged, Confirmed, Shelved, Suppressed;
        public JsonValue Raw;
        public static Alarm From(JsonValue v)
        {
            return new Alarm
            {
                Id = v["id"].AsInt(), AssetId = v["asset_id"].AsInt(), SiteId = v["site_id"].AsInt(), Severity = v["severity"].AsInt(),
                Condition = v["condition"].AsString(), Message = v["message"].AsString(), State = v["state"].AsString(),
                Priority = v["priority"].AsString(), RaisedAt = v["raised_at"].AsString(), AcknowledgedBy = v["acknowledged_by"].AsString(),
                Active = v["active"].AsBool(), Acknowledged = v["acknowledged"].AsBool(), Confirmed = v["confirmed"].AsBool(),
                Shelved = v["shelved"].AsBool(), Suppressed = v["suppressed"].AsBool(), Raw = v,
            };
        }
    }

    /// <summary>GET /alarms/{id}/teleport: the affected asset's best registered camera.</summary>
    public sealed class Teleport
    {
        public int AlarmId, AssetId, CameraId, RegistrationId;
        public int? PhotoId;
        public double DPnp;
        public string Frame, AxisMapping, PhotoUrl, LatestPhotoUrl;
        public PosedCamera Camera;
        public PosedOverlay Overlay;
        public JsonValue Raw;
        public static Teleport From(JsonValue v)
        {
            return new Teleport
            {
                AlarmId = v["alarm_id"].AsInt(), AssetId = v["asset_id"].AsInt(), CameraId = v["camera_id"].AsInt(),
                RegistrationId = v["registration_id"].AsInt(), PhotoId = v["photo_id"].AsNullableInt(), DPnp = v["d_pnp"].AsDouble(),
                Frame = v["frame"].AsString(), AxisMapping = v["axis_mapping"].AsString(), PhotoUrl = v["photo_url"].AsString(),
                LatestPhotoUrl = v["latest_photo_url"].AsString(), Camera = PosedCamera.From(v["camera"]),
                Overlay = PosedOverlay.From(v["overlay"]), Raw = v,
            };
        }
    }

    /// <summary>One message of GET /events/stream: `id`, `event` (its type), `data` (JSON).</summary>
    public sealed class ServerEvent
    {
        public long Id;
        public string Type;
        public JsonValue Data;
    }

    /// <summary>A keyset page: `items` and the opaque `next_cursor` (null on the last page).</summary>
    public sealed class Page<T>
    {
        public readonly List<T> Items;
        public readonly string NextCursor;
        public Page(List<T> items, string nextCursor) { Items = items; NextCursor = nextCursor; }

        public static Page<T> From(JsonValue v, Func<JsonValue, T> read)
        {
            var items = new List<T>();
            foreach (var item in v["items"].Items) items.Add(read(item));
            return new Page<T>(items, v["next_cursor"].AsString(null));
        }
    }

    /// <summary>The latest photo: its bytes and whether they changed since the last call
    /// (false after a 304, when the bytes are the cached ones).</summary>
    public sealed class PhotoResult
    {
        public byte[] Bytes;
        public string ETag, ContentType;
        public bool Changed;
    }
}
