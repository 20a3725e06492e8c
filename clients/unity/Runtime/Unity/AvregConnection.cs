// The server a scene talks to: one AvregClient (base URL + token) that the other components
// share. Put it on any GameObject and drag it onto them.
using UnityEngine;

namespace Avreg.Unity
{
    [DisallowMultipleComponent]
    public sealed class AvregConnection : MonoBehaviour
    {
        [Tooltip("The server, e.g. http://127.0.0.1:8000 (the client adds /api/v1)")]
        public string baseUrl = "http://127.0.0.1:8000";

        [Tooltip("An API token: flask --app wsgi tokens create --role viewer --name vr")]
        public string token = "";

        AvregClient _client;

        public AvregClient Client
        {
            get
            {
                if (_client == null) _client = new AvregClient(baseUrl, token, new UnityWebRequestTransport());
                return _client;
            }
        }

        /// <summary>Use another server or token from now on (a new client, a new photo cache).</summary>
        public void Reconnect(string newBaseUrl, string newToken)
        {
            baseUrl = newBaseUrl;
            token = newToken;
            _client = null;
        }
    }
}
