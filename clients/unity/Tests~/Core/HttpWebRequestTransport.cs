// The tests' transport: System.Net.HttpWebRequest (in Mono's System.dll, so the test run needs
// nothing beyond Debian's mono-mcs). Blocking I/O on a pool thread; cancelling aborts the
// request, which closes the connection (what a dropped network does to a stream).
using System;
using System.IO;
using System.Net;
using System.Threading;
using System.Threading.Tasks;

namespace Avreg.Tests
{
    public sealed class HttpWebRequestTransport : IHttpTransport
    {
        public int Requests;

        public Task<HttpResponse> SendAsync(HttpRequest request, CancellationToken cancel)
        {
            return Task.Run(() => Run(request, null, cancel));
        }

        public Task<HttpResponse> StreamAsync(HttpRequest request, Action<byte[], int> onData, CancellationToken cancel)
        {
            if (onData == null) throw new ArgumentNullException("onData");
            return Task.Run(() => Run(request, onData, cancel));
        }

        HttpResponse Run(HttpRequest request, Action<byte[], int> onData, CancellationToken cancel)
        {
            cancel.ThrowIfCancellationRequested();
            Interlocked.Increment(ref Requests);
            var web = (HttpWebRequest)WebRequest.Create(request.Url);
            web.Method = request.Method;
            web.AllowAutoRedirect = false;
            web.KeepAlive = onData == null;
            web.Proxy = null;
            if (request.TimeoutSeconds > 0)
            {
                web.Timeout = request.TimeoutSeconds * 1000;
                web.ReadWriteTimeout = request.TimeoutSeconds * 1000;
            }
            else
            {
                web.Timeout = Timeout.Infinite;
                web.ReadWriteTimeout = Timeout.Infinite;
            }
            foreach (var h in request.Headers)
            {
                if (string.Equals(h.Key, "Accept", StringComparison.OrdinalIgnoreCase)) web.Accept = h.Value;
                else if (string.Equals(h.Key, "If-None-Match", StringComparison.OrdinalIgnoreCase)) web.Headers[HttpRequestHeader.IfNoneMatch] = h.Value;
                else web.Headers[h.Key] = h.Value;
            }
            using (cancel.Register(() => { try { web.Abort(); } catch (Exception) { } }))
            {
                HttpWebResponse response;
                try
                {
                    if (request.Body != null)
                    {
                        web.ContentType = request.ContentType ?? "application/octet-stream";
                        web.ContentLength = request.Body.Length;
                        using (var s = web.GetRequestStream()) s.Write(request.Body, 0, request.Body.Length);
                    }
                    response = (HttpWebResponse)web.GetResponse();
                }
                catch (WebException e)
                {
                    cancel.ThrowIfCancellationRequested();
                    if (e.Response == null) throw new TransportException(e.Message, e);
                    response = (HttpWebResponse)e.Response;
                }
                using (response)
                {
                    var result = new HttpResponse { Status = (int)response.StatusCode };
                    foreach (string key in response.Headers.AllKeys) result.Headers[key] = response.Headers[key];
                    try
                    {
                        using (var body = response.GetResponseStream())
                        {
                            bool stream = onData != null && result.IsSuccess;
                            var buffer = new byte[stream ? 4096 : 65536];
                            var all = stream ? null : new MemoryStream();
                            int n;
                            while ((n = body.Read(buffer, 0, buffer.Length)) > 0)
                            {
                                if (stream) onData(buffer, n);
                                else all.Write(buffer, 0, n);
                            }
                            if (!stream) result.Body = all.ToArray();
                        }
                    }
                    catch (Exception e) when (e is IOException || e is WebException || e is ObjectDisposedException)
                    {
                        cancel.ThrowIfCancellationRequested();
                        throw new TransportException("connection lost: " + e.Message, e);
                    }
                    return result;
                }
            }
        }
    }
}
