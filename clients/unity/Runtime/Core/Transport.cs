// The HTTP seam: the core speaks to an IHttpTransport, so it runs under Unity
// (UnityWebRequestTransport, Runtime/Unity) and under plain .NET/Mono (the tests'
// HttpWebRequest transport) alike.
using System;
using System.Collections.Generic;
using System.Threading;
using System.Threading.Tasks;

namespace Avreg
{
    public sealed class HttpRequest
    {
        public string Method = "GET";
        public string Url;
        public readonly Dictionary<string, string> Headers =
            new Dictionary<string, string>(StringComparer.OrdinalIgnoreCase);
        public byte[] Body;
        public string ContentType;
        /// <summary>Seconds before the transport gives up (0: no limit, for event streams).</summary>
        public int TimeoutSeconds = 30;
    }

    public sealed class HttpResponse
    {
        public int Status;
        public readonly Dictionary<string, string> Headers =
            new Dictionary<string, string>(StringComparer.OrdinalIgnoreCase);
        public byte[] Body = new byte[0];

        public string Header(string name)
        {
            string v;
            return Headers.TryGetValue(name, out v) ? v : null;
        }

        public bool IsSuccess { get { return Status >= 200 && Status < 300; } }
    }

    /// <summary>Thrown by a transport when no HTTP answer came (refused, reset, DNS, timeout).</summary>
    public sealed class TransportException : Exception
    {
        public TransportException(string message, Exception inner = null) : base(message, inner) { }
    }

    public interface IHttpTransport
    {
        /// <summary>Send one request and read the whole answer, whatever its status.
        /// Throws <see cref="TransportException"/> when there is no answer.</summary>
        Task<HttpResponse> SendAsync(HttpRequest request, CancellationToken cancel);

        /// <summary>Send a request whose answer body is a stream (SSE): for a 2xx answer,
        /// <paramref name="onData"/> gets each chunk as it arrives and the task ends when the
        /// server ends the body (Body stays empty); any other status is read whole into Body.
        /// Cancelling closes the connection and ends the task with OperationCanceledException.
        /// A connection lost mid-body throws <see cref="TransportException"/>.</summary>
        Task<HttpResponse> StreamAsync(HttpRequest request, Action<byte[], int> onData,
            CancellationToken cancel);
    }
}
