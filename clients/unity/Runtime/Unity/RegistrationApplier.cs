// Puts a Camera and a Quad where a registration (or a teleport) says, exactly as the README's
// "Unity package" section describes (DESIGN §4):
//   camera.transform.SetPositionAndRotation(camera.position, camera.rotation)
//   camera.fieldOfView = camera.vertical_fov_deg                      (vertical, degrees)
//   lens shift ≠ 0: a physical camera, gate fit Vertical, sensor with the photo's aspect,
//                   camera.lensShift = camera.lens_shift
//   quad.SetPositionAndRotation(overlay.position, overlay.rotation)
//   quad.localScale = (overlay.width, overlay.height, 1)               (Unity's built-in Quad)
// The photo's top-left corner is then the Quad's local (−½, +½).
using UnityEngine;

namespace Avreg.Unity
{
    public sealed class RegistrationApplier : MonoBehaviour
    {
        [Tooltip("The VR camera to teleport (default: Camera.main)")]
        public Camera targetCamera;

        [Tooltip("A Quad (1 × 1 m, facing −z) that shows the photo")]
        public Transform quad;

        [Tooltip("Also set the camera's aspect to the photo's (off when the headset owns it)")]
        public bool matchAspect = false;

        /// <summary>Sensor height (mm) used when a lens shift needs a physical camera; only
        /// the aspect matters for the image.</summary>
        public float sensorHeightMm = 24f;

        public Registration Current { get; private set; }

        public void Apply(Registration registration)
        {
            Current = registration;
            Apply(registration.Camera, registration.Overlay);
        }

        public void Apply(Teleport teleport)
        {
            Apply(teleport.Camera, teleport.Overlay);
        }

        /// <summary>Either may be null: only the other is applied.</summary>
        public void Apply(PosedCamera pose, PosedOverlay overlay)
        {
            var cam = targetCamera != null ? targetCamera : Camera.main;
            if (cam != null && pose != null)
            {
                cam.transform.SetPositionAndRotation(pose.Position.ToVector3(), pose.Rotation.ToQuaternion());
                double aspect = overlay != null && overlay.Height > 0 ? overlay.Width / overlay.Height : 0;
                bool shifted = pose.LensShift.X != 0 || pose.LensShift.Y != 0;
                if (shifted && aspect > 0)
                {
                    cam.usePhysicalProperties = true;
                    cam.gateFit = Camera.GateFitMode.Vertical;
                    cam.sensorSize = new Vector2((float)(sensorHeightMm * aspect), sensorHeightMm);
                    cam.lensShift = pose.LensShift.ToVector2();
                }
                else if (cam.usePhysicalProperties)
                {
                    cam.lensShift = Vector2.zero;
                }
                cam.fieldOfView = (float)pose.VerticalFovDeg; // after the sensor: it sets focalLength
                if (matchAspect && aspect > 0) cam.aspect = (float)aspect;
            }
            if (quad != null && overlay != null)
            {
                quad.SetPositionAndRotation(overlay.Position.ToVector3(), overlay.Rotation.ToQuaternion());
                quad.localScale = new Vector3((float)overlay.Width, (float)overlay.Height, 1f);
            }
        }
    }
}
