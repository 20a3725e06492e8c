// Server-Sent Events: the parser of the WHATWG HTML standard §9.2.6 ("Interpreting an event
// stream"), fed raw bytes in whatever chunks the transport delivers, and EventStream, which
// follows /api/v1/events/stream through reconnects: it resumes with Last-Event-ID (the server
// replays exactly the events after it, DESIGN §6), honours the server's `retry:` and backs off
// exponentially while the server cannot be reached.
using System;
using System.Collections.Generic;
using System.Globalization;
using System.Text;
using System.Threading;
using System.Threading.Tasks;

namespace Avreg
{
    public sealed class SseMessage
    {
        public string Id;        // the last event ID in force when this message was dispatched
        public string Event;     // "message" when the stream named no type
        public string Data;
    }

    public sealed class SseParser
    {
        readonly Decoder _decoder = new UTF8Encoding(false, false).GetDecoder();
        readonly StringBuilder _line = new StringBuilder();
        readonly StringBuilder _data = new StringBuilder();
        string _eventType = "";
        bool _hasData;
        bool _lastWasCr;
        bool _atStart = true;
        char[] _chars = new char[0];

        /// <summary>The stream's last event ID buffer (persists across messages and, for the
        /// caller's reconnect, across connections).</summary>
        public string LastEventId = "";
        /// <summary>The last `retry:` the server sent, in ms, or null.</summary>
        public int? RetryMs;

        public event Action<SseMessage> Message;

        public void Feed(byte[] buffer, int count)
        {
            int n = _decoder.GetCharCount(buffer, 0, count, false);
            if (_chars.Length < n) _chars = new char[n];
            n = _decoder.GetChars(buffer, 0, count, _chars, 0, false);
            for (int i = 0; i < n; i++) FeedChar(_chars[i]);
        }

        public void Feed(string text)
        {
            foreach (char c in text) FeedChar(c);
        }

        /// <summary>A new connection: a half-received line or message is dropped (the
        /// standard discards an undispatched message at end of stream); LastEventId stays.</summary>
        public void Reset()
        {
            _line.Length = 0;
            _data.Length = 0;
            _hasData = false;
            _eventType = "";
            _lastWasCr = false;
            _atStart = true;
            _decoder.Reset();
        }

        void FeedChar(char c)
        {
            if (_atStart)
            {
                _atStart = false;
                if (c == '\uFEFF') return; // one leading BOM is ignored
            }
            if (c == '\n' && _lastWasCr) { _lastWasCr = false; return; } // CRLF
            _lastWasCr = c == '\r';
            if (c == '\r' || c == '\n')
            {
                ProcessLine(_line.ToString());
                _line.Length = 0;
                return;
            }
            _line.Append(c);
        }

        void ProcessLine(string line)
        {
            if (line.Length == 0) { Dispatch(); return; }
            if (line[0] == ':') return; // a comment (the server's keep-alive)
            string field, value;
            int colon = line.IndexOf(':');
            if (colon < 0) { field = line; value = ""; }
            else
            {
                field = line.Substring(0, colon);
                value = line.Substring(colon + 1);
                if (value.Length > 0 && value[0] == ' ') value = value.Substring(1);
            }
            switch (field)
            {
                case "event": _eventType = value; break;
                case "data":
                    _data.Append(value).Append('\n');
                    _hasData = true;
                    break;
                case "id":
                    if (value.IndexOf('\0') < 0) LastEventId = value;
                    break;
                case "retry":
                    int ms;
                    bool digits = value.Length > 0;
                    foreach (char ch in value) if (ch < '0' || ch > '9') digits = false;
                    if (digits && int.TryParse(value, NumberStyles.None, CultureInfo.InvariantCulture, out ms)) RetryMs = ms;
                    break;
                default: break; // unknown fields are ignored
            }
        }

        void Dispatch()
        {
            if (!_hasData) { _eventType = ""; return; }
            string data = _data.ToString(0, _data.Length - 1); // drop the last LF
            var msg = new SseMessage { Id = LastEventId, Event = _eventType.Length > 0 ? _eventType : "message", Data = data };
            _data.Length = 0;
            _hasData = false;
            _eventType = "";
            var handler = Message;
            if (handler != null) handler(msg);
        }
    }

    /// <summary>Follows GET /api/v1/events/stream until cancelled, reconnecting with
    /// Last-Event-ID: no event is missed or delivered twice across a reconnect.</summary>
    public sealed class EventStream
    {
        readonly AvregClient _client;
        readonly SseParser _parser = new SseParser();
        readonly object _lock = new object();
        long? _lastId;
        Action<ServerEvent> _onEvent;

        /// <summary>Only these types (comma-separated; `alarm.*` works), or null for all.</summary>
        public string Types;
        /// <summary>First reconnect delay after a failure; the server's `retry:` replaces it.</summary>
        public TimeSpan InitialBackoff = TimeSpan.FromSeconds(1);
        public TimeSpan MaxBackoff = TimeSpan.FromSeconds(30);
        /// <summary>Waits between connections (tests inject their own; default Task.Delay).</summary>
        public Func<TimeSpan, CancellationToken, Task> Delay = (t, c) => Task.Delay(t, c);
        /// <summary>Ask the server to end each connection after this many seconds (the API's
        /// `max_s`); null keeps it open. The stream reconnects either way.</summary>
        public double? MaxConnectionSeconds;

        /// <summary>Raised before each reconnect: attempt number (1 = first after a failure,
        /// 0 = after a clean end), the delay, the error (null after a clean end).</summary>
        public event Action<int, TimeSpan, Exception> Reconnecting;
        /// <summary>Raised when a connection is answered 200.</summary>
        public event Action Connected;

        public int Connections { get; private set; }

        public EventStream(AvregClient client, long? lastEventId)
        {
            _client = client;
            _lastId = lastEventId;
            _parser.Message += Deliver;
        }

        public long? LastEventId { get { lock (_lock) return _lastId; } }

        /// <summary>Deliver every event to <paramref name="onEvent"/> (on the transport's
        /// thread, or the caller's context in Unity) until <paramref name="cancel"/>. A 401, 403
        /// or 422 answer ends the loop with its ApiException; other failures back off.</summary>
        public async Task RunAsync(Action<ServerEvent> onEvent, CancellationToken cancel)
        {
            if (onEvent == null) throw new ArgumentNullException("onEvent");
            _onEvent = onEvent;
            int failures = 0;
            while (!cancel.IsCancellationRequested)
            {
                Exception error = null;
                bool answered = false;
                try
                {
                    if (!LastEventId.HasValue)
                    {
                        // Pin "now" to an id first: a reconnect before the first event would
                        // otherwise start from a later "now" and miss what came between.
                        long latest = await _client.GetLatestEventIdAsync(cancel);
                        lock (_lock) if (!_lastId.HasValue) _lastId = latest;
                    }
                    var request = _client.BuildStreamRequest(LastEventId, Types, MaxConnectionSeconds);
                    _parser.Reset();
                    var response = await _client.Transport.StreamAsync(request, (buf, n) =>
                    {
                        if (!answered)
                        {
                            answered = true;
                            Connections++;
                            var c = Connected;
                            if (c != null) c();
                        }
                        _parser.Feed(buf, n);
                    }, cancel);
                    if (!response.IsSuccess)
                    {
                        var problem = ApiException.FromResponse(response);
                        throw problem;
                    }
                    else if (!answered)
                    {
                        answered = true; // a 200 with an empty body
                        Connections++;
                    }
                }
                catch (OperationCanceledException)
                {
                    if (cancel.IsCancellationRequested) return;
                    error = new TransportException("the stream was aborted");
                }
                catch (TransportException e) { error = e; }
                catch (ApiException e)
                {
                    if (e.Status == 401 || e.Status == 403 || e.Status == 422) throw;
                    error = e;
                }
                if (cancel.IsCancellationRequested) return;
                TimeSpan wait;
                if (error == null || answered)
                {
                    failures = 0;
                    wait = _parser.RetryMs.HasValue ? TimeSpan.FromMilliseconds(_parser.RetryMs.Value) : InitialBackoff;
                }
                else
                {
                    failures++;
                    wait = Backoff(failures, error);
                }
                var r = Reconnecting;
                if (r != null) r(error == null ? 0 : Math.Max(failures, 1), wait, error);
                try { await Delay(wait, cancel); }
                catch (OperationCanceledException) { return; }
            }
        }

        TimeSpan Backoff(int failures, Exception error)
        {
            var api = error as ApiException;
            if (api != null && api.RetryAfterSeconds.HasValue)
                return TimeSpan.FromSeconds(Math.Min(api.RetryAfterSeconds.Value, MaxBackoff.TotalSeconds));
            double first = _parser.RetryMs.HasValue ? _parser.RetryMs.Value / 1000.0 : InitialBackoff.TotalSeconds;
            double s = first * Math.Pow(2, Math.Min(failures - 1, 16));
            return TimeSpan.FromSeconds(Math.Min(s, MaxBackoff.TotalSeconds));
        }

        void Deliver(SseMessage msg)
        {
            long id;
            if (!long.TryParse(msg.Id, NumberStyles.None, CultureInfo.InvariantCulture, out id)) return;
            lock (_lock)
            {
                if (_lastId.HasValue && id <= _lastId.Value) return; // replayed already
                _lastId = id;
            }
            JsonValue data;
            try { data = Json.Parse(msg.Data); }
            catch (JsonParseException) { data = JsonValue.FromString(msg.Data); }
            _onEvent(new ServerEvent { Id = id, Type = msg.Event, Data = data });
        }
    }
}
