// The Unity transport: UnityWebRequest (works on every Unity platform, WebGL included), its
// completion turned into a Task. Event streams use a DownloadHandlerScript, which hands over
// each chunk as it arrives. Call from the main thread, as UnityWebRequest requires.
using System;
using System.Collections.Generic;
using System.IO;
using System.Threading;
using System.Threading.Tasks;
using UnityEngine;
using UnityEngine.Networking;

namespace Avreg.Unity
{
    public sealed class UnityWebRequestTransport : IHttpTransport
    {
        public Task<HttpResponse> SendAsync(HttpRequest request, CancellationToken cancel)
        {
            return Run(request, new DownloadHandlerBuffer(), null, cancel);
        }

        public Task<HttpResponse> StreamAsync(HttpRequest request, Action<byte[], int> onData, CancellationToken cancel)
        {
            if (onData == null) throw new ArgumentNullException("onData");
            return Run(request, null, onData, cancel);
        }

        static Task<HttpResponse> Run(HttpRequest request, DownloadHandler buffer, Action<byte[], int> onData,
            CancellationToken cancel)
        {
            var done = new TaskCompletionSource<HttpResponse>();
            if (cancel.IsCancellationRequested)
            {
                done.SetCanceled();
                return done.Task;
            }
            var web = new UnityWebRequest(request.Url, request.Method);
            StreamHandler streamHandler = null;
            if (onData != null)
            {
                streamHandler = new StreamHandler(web, onData);
                web.downloadHandler = streamHandler;
            }
            else
            {
                web.downloadHandler = buffer;
            }
            if (request.Body != null)
            {
                var upload = new UploadHandlerRaw(request.Body);
                upload.contentType = request.ContentType ?? "application/octet-stream";
                web.uploadHandler = upload;
            }
            foreach (var h in request.Headers) web.SetRequestHeader(h.Key, h.Value);
            web.timeout = request.TimeoutSeconds; // 0: none (event streams)
            bool cancelled = false;
            var registration = cancel.Register(() => { cancelled = true; web.Abort(); });
            var operation = web.SendWebRequest();
            operation.completed += _ =>
            {
                registration.Dispose();
                try
                {
                    if (cancelled)
                    {
                        done.TrySetCanceled();
                        return;
                    }
                    long status = web.responseCode;
                    if (status == 0 || web.result == UnityWebRequest.Result.ConnectionError)
                    {
                        done.TrySetException(new TransportException(web.error ?? "no answer"));
                        return;
                    }
                    var response = new HttpResponse { Status = (int)status };
                    var headers = web.GetResponseHeaders();
                    if (headers != null) foreach (var h in headers) response.Headers[h.Key] = h.Value;
                    if (streamHandler != null)
                    {
                        if (!response.IsSuccess) response.Body = streamHandler.Buffered();
                        else if (web.result == UnityWebRequest.Result.DataProcessingError)
                        {
                            done.TrySetException(new TransportException(web.error ?? "stream broken"));
                            return;
                        }
                    }
                    else
                    {
                        response.Body = web.downloadHandler.data ?? new byte[0];
                    }
                    done.TrySetResult(response);
                }
                catch (Exception e)
                {
                    done.TrySetException(e);
                }
                finally
                {
                    web.Dispose();
                }
            };
            return done.Task;
        }

        /// <summary>Chunks of a 2xx body go to the event parser as they arrive; an error
        /// answer's body is kept for its problem+json.</summary>
        sealed class StreamHandler : DownloadHandlerScript
        {
            readonly UnityWebRequest _web;
            readonly Action<byte[], int> _onData;
            readonly MemoryStream _error = new MemoryStream();

            public StreamHandler(UnityWebRequest web, Action<byte[], int> onData) : base(new byte[16384])
            {
                _web = web;
                _onData = onData;
            }

            protected override bool ReceiveData(byte[] data, int dataLength)
            {
                long status = _web.responseCode;
                if (status >= 200 && status < 300) _onData(data, dataLength);
                else _error.Write(data, 0, dataLength);
                return true;
            }

            public byte[] Buffered() { return _error.ToArray(); }
        }
    }
}
