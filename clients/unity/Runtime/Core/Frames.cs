// Unity's camera model in doubles, from Unity's documented behaviour and DESIGN §4, so the
// core can check a registration (and compute d_av) without UnityEngine:
//   - Transform.SetPositionAndRotation(p, q): a camera-local point l is at p + q·l;
//   - the camera looks along its local +z, x right, y up (left-handed);
//   - Camera.fieldOfView is the vertical field of view in degrees: f = (h/2) / tan(fov/2) px;
//   - WorldToScreenPoint: screen pixels from the bottom-left corner, y up;
//   - Camera.lensShift (physical camera) shifts the frustum by that fraction of the sensor:
//     the projection matrix gains m02 = 2·shift.x, m12 = 2·shift.y, so a point moves by
//     −shift.x·w, −shift.y·h on screen (DESIGN §4's lens_shift = {−(cx − w/2)/w, (cy − h/2)/h}
//     puts the principal point back at (cx, cy)).
using System;
using System.Collections.Generic;

namespace Avreg
{
    public static class UnityCameraModel
    {
        /// <summary>Unity screen point (x right, y up from the bottom, px) of a Unity-world
        /// point seen by <paramref name="camera"/> through a viewport width × height;
        /// <paramref name="depth"/> is the camera-local z (≤ 0: behind the camera).</summary>
        public static Vec2d WorldToScreenPoint(PosedCamera camera, double width, double height, Vec3d pointUnity, out double depth)
        {
            if (width <= 0 || height <= 0) throw new ArgumentOutOfRangeException("width", "viewport must be positive");
            if (!(camera.VerticalFovDeg > 0 && camera.VerticalFovDeg < 180))
                throw new ArgumentOutOfRangeException("camera", "vertical_fov_deg must be in (0, 180)");
            Vec3d local = camera.Rotation.Inverse.Rotate(pointUnity - camera.Position);
            depth = local.Z;
            double f = (height / 2.0) / Math.Tan(camera.VerticalFovDeg * Math.PI / 360.0);
            double x = width / 2.0 + f * local.X / local.Z - camera.LensShift.X * width;
            double y = height / 2.0 + f * local.Y / local.Z - camera.LensShift.Y * height;
            return new Vec2d(x, y);
        }

        /// <summary>Screen (y up) → image pixel (origin at the top-left pixel's corner, y down).</summary>
        public static Vec2d ScreenToImagePixel(Vec2d screen, double height)
        {
            return new Vec2d(screen.X, height - screen.Y);
        }

        /// <summary>The image pixel where a registered camera sees a Unity-world point.</summary>
        public static Vec2d ProjectToImage(PosedCamera camera, int width, int height, Vec3d pointUnity, out double depth)
        {
            return ScreenToImagePixel(WorldToScreenPoint(camera, width, height, pointUnity, out depth), height);
        }

        /// <summary>A photo pixel on the overlay Quad (scaled width × height, local (−½, +½) the
        /// photo's top-left corner), in the Unity world: paper 001's invisible children of the
        /// rectangle (eqs. 11–14, used by eq. 19). Exact because the rectangle is the image's
        /// back-projection onto a plane normal to the optical axis.</summary>
        public static Vec3d PixelOnOverlay(PosedOverlay overlay, int imageWidth, int imageHeight, double u, double v)
        {
            var local = new Vec3d((u / imageWidth - 0.5) * overlay.Width, (0.5 - v / imageHeight) * overlay.Height, 0);
            return overlay.Position + overlay.Rotation.Rotate(local);
        }

        /// <summary>d_av (paper 001 eq. 19): the mean screen distance, px, between each model
        /// keypoint and its photo keypoint on the overlay, seen by a viewer camera. Pairs with
        /// either point behind the viewer are left out; NaN when none is visible.</summary>
        public static double DAv(PosedCamera viewer, double viewportWidth, double viewportHeight,
            IList<Vec3d> modelPoints, IList<Vec3d> overlayPoints)
        {
            if (modelPoints.Count != overlayPoints.Count) throw new ArgumentException("one overlay point per model point");
            double sum = 0;
            int n = 0;
            for (int i = 0; i < modelPoints.Count; i++)
            {
                double dm, dv;
                var a = WorldToScreenPoint(viewer, viewportWidth, viewportHeight, modelPoints[i], out dm);
                var b = WorldToScreenPoint(viewer, viewportWidth, viewportHeight, overlayPoints[i], out dv);
                if (dm <= 0 || dv <= 0) continue;
                sum += a.DistanceTo(b);
                n++;
            }
            return n == 0 ? double.NaN : sum / n;
        }
    }
}
