// Keeps a Quad's texture on a camera's latest photo (polling with ETag revalidation: a 304
// keeps the texture and downloads nothing) and hides the Quad when the viewer has moved so
// far from the photo's pose that parallax makes the overlay misleading: d_av (paper 001
// eq. 19, the mean screen distance between each model keypoint and its photo keypoint on the
// overlay) above the camera's dav_threshold_px hides it (paper 001 §5.3).
using System;
using System.Collections;
using System.Collections.Generic;
using System.Threading.Tasks;
using UnityEngine;

namespace Avreg.Unity
{
    public sealed class PhotoOverlay : MonoBehaviour
    {
        public AvregConnection connection;

        [Tooltip("The API camera whose photos this Quad shows")]
        public int cameraId;

        [Tooltip("The Quad's renderer (its material's main texture is replaced)")]
        public Renderer quadRenderer;

        [Tooltip("Positions the Quad (and, with teleportCamera, the VR camera) from the registration")]
        public RegistrationApplier applier;

        public bool teleportCamera = false;

        [Tooltip("The camera whose view d_av is measured in (default: Camera.main)")]
        public Camera viewer;

        [Tooltip("Seconds between latest-photo requests")]
        public float pollSeconds = 5f;

        [Tooltip("Hide above this d_av, px; ≤ 0 uses the camera's dav_threshold_px")]
        public float davThresholdPx = 0f;

        [Tooltip("Longer side of the photo to fetch (a kept thumbnail); 0: full size")]
        public int maxSide = 0;

        /// <summary>d_av in the viewer's current view, px (NaN before a registration).</summary>
        public double CurrentDAv { get; private set; }
        public Registration Registration { get; private set; }

        Texture2D _texture;
        Coroutine _poll;
        double _threshold = double.PositiveInfinity;
        readonly List<Vec3d> _model = new List<Vec3d>();
        readonly List<Vec3d> _onOverlay = new List<Vec3d>();

        void OnEnable()
        {
            CurrentDAv = double.NaN;
            _poll = StartCoroutine(Run());
        }

        void OnDisable()
        {
            if (_poll != null) StopCoroutine(_poll);
            _poll = null;
        }

        /// <summary>Show another camera (e.g. a teleport's camera_id).</summary>
        public void Show(int newCameraId)
        {
            cameraId = newCameraId;
            OnDisable();
            if (enabled) OnEnable();
        }

        static IEnumerator Await(Task task)
        {
            while (!task.IsCompleted) yield return null;
        }

        IEnumerator Run()
        {
            var client = connection.Client;
            var load = LoadRegistration(client);
            yield return Await(load);
            if (load.IsFaulted) Debug.LogException(load.Exception.GetBaseException());
            while (true)
            {
                var fetch = client.GetLatestPhotoAsync(cameraId, maxSide > 0 ? (int?)maxSide : null);
                yield return Await(fetch);
                if (fetch.IsFaulted)
                {
                    var api = fetch.Exception.GetBaseException() as ApiException;
                    if (api == null || api.Status != 404) Debug.LogWarning("photo of camera " + cameraId + ": " + fetch.Exception.GetBaseException().Message);
                }
                else if (fetch.Result.Changed)
                {
                    if (_texture == null) _texture = new Texture2D(2, 2);
                    if (_texture.LoadImage(fetch.Result.Bytes) && quadRenderer != null) quadRenderer.material.mainTexture = _texture;
                }
                yield return new WaitForSeconds(pollSeconds);
            }
        }

        async Task LoadRegistration(AvregClient client)
        {
            var camera = await client.GetCameraAsync(cameraId);
            var registration = await client.GetRegistrationAsync(cameraId, "unity");
            var scene = await client.GetSceneAsync(camera.SiteId, "unity");
            _threshold = davThresholdPx > 0 ? davThresholdPx : camera.DavThresholdPx;
            var model = new Dictionary<string, Vec3d>();
            foreach (var asset in scene.Assets)
                if (asset.Id == camera.AssetId)
                    foreach (var k in asset.ModelKeypoints) model[k.Name] = k.Position;
            _model.Clear();
            _onOverlay.Clear();
            foreach (var r in registration.Residuals)
            {
                Vec3d m;
                if (r.Rejected || !model.TryGetValue(r.Name, out m)) continue;
                _model.Add(m);
                _onOverlay.Add(UnityCameraModel.PixelOnOverlay(registration.Overlay, registration.Intrinsics.Width, registration.Intrinsics.Height, r.X, r.Y));
            }
            Registration = registration;
            if (applier != null)
            {
                if (teleportCamera) applier.Apply(registration);
                else applier.Apply(null, registration.Overlay);
            }
        }

        void Update()
        {
            var cam = viewer != null ? viewer : Camera.main;
            if (cam == null || _model.Count == 0 || quadRenderer == null) return;
            CurrentDAv = UnityCameraModel.DAv(cam.ToPosedCamera(), cam.pixelWidth, cam.pixelHeight, _model, _onOverlay);
            quadRenderer.enabled = !(CurrentDAv > _threshold) && !double.IsNaN(CurrentDAv);
        }
    }
}
