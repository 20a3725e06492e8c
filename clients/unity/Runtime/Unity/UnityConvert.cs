// The API's frame=unity values are Unity's already (left-handed, y up, metres; quaternions
// {x, y, z, w}): converting is a cast to float.
using UnityEngine;

namespace Avreg.Unity
{
    public static class UnityConvert
    {
        public static Vector3 ToVector3(this Vec3d v) { return new Vector3((float)v.X, (float)v.Y, (float)v.Z); }
        public static Quaternion ToQuaternion(this Quatd q) { return new Quaternion((float)q.X, (float)q.Y, (float)q.Z, (float)q.W); }
        public static Vector2 ToVector2(this Vec2d v) { return new Vector2((float)v.X, (float)v.Y); }
        public static Vec3d ToVec3d(this Vector3 v) { return new Vec3d(v.x, v.y, v.z); }
        public static Quatd ToQuatd(this Quaternion q) { return new Quatd(q.x, q.y, q.z, q.w); }
        public static Vec2d ToVec2d(this Vector2 v) { return new Vec2d(v.x, v.y); }

        /// <summary>A live Unity camera as the core's PosedCamera (for d_av).</summary>
        public static PosedCamera ToPosedCamera(this Camera camera)
        {
            return new PosedCamera
            {
                Position = camera.transform.position.ToVec3d(),
                Rotation = camera.transform.rotation.ToQuatd(),
                VerticalFovDeg = camera.fieldOfView,
                LensShift = camera.usePhysicalProperties ? camera.lensShift.ToVec2d() : new Vec2d(0, 0),
            };
        }
    }
}
