// The event stream's alarm events as UnityEvents on the main thread: the stream runs in the
// background (reconnecting with Last-Event-ID and backing off, see EventStream); Update()
// drains what arrived and invokes the events.
using System;
using System.Collections.Concurrent;
using System.Threading;
using System.Threading.Tasks;
using UnityEngine;
using UnityEngine.Events;

namespace Avreg.Unity
{
    /// <summary>One alarm event: alarm.raised, alarm.changed (acknowledged, shelved, …) or
    /// alarm.cleared, with the alarm as the server describes it.</summary>
    public sealed class AlarmNotice
    {
        public long EventId;
        public string Type, Action, Condition, State, Priority, Message;
        public int AlarmId, AssetId, SiteId;
        public JsonValue Data;

        public static AlarmNotice From(ServerEvent e)
        {
            var d = e.Data;
            return new AlarmNotice
            {
                EventId = e.Id, Type = e.Type, Action = d["action"].AsString(), Condition = d["condition"].AsString(),
                State = d["state"].AsString(), Priority = d["priority"].AsString(), Message = d["message"].AsString(),
                AlarmId = d["id"].AsInt(), AssetId = d["asset_id"].AsInt(), SiteId = d["site_id"].AsInt(), Data = d,
            };
        }
    }

    [Serializable]
    public sealed class AlarmNoticeEvent : UnityEvent<AlarmNotice> { }

    public sealed class AlarmFeed : MonoBehaviour
    {
        public AvregConnection connection;

        [Tooltip("Event types to follow (comma-separated; alarm.* is every alarm event)")]
        public string types = "alarm.*";

        public AlarmNoticeEvent onRaised = new AlarmNoticeEvent();
        public AlarmNoticeEvent onChanged = new AlarmNoticeEvent();
        public AlarmNoticeEvent onCleared = new AlarmNoticeEvent();
        public AlarmNoticeEvent onAny = new AlarmNoticeEvent();

        /// <summary>The last event delivered: re-enabling resumes after it.</summary>
        public long? LastEventId { get; private set; }

        readonly ConcurrentQueue<ServerEvent> _arrived = new ConcurrentQueue<ServerEvent>();
        CancellationTokenSource _stop;
        EventStream _stream;

        void OnEnable()
        {
            _stop = new CancellationTokenSource();
            _stream = connection.Client.Events(LastEventId, types);
            _stream.Reconnecting += (attempt, delay, error) =>
            {
                if (error != null) Debug.LogWarning("event stream: " + error.Message + "; again in " + delay.TotalSeconds + " s");
            };
            var run = _stream.RunAsync(e => _arrived.Enqueue(e), _stop.Token);
            run.ContinueWith(t => Debug.LogException(t.Exception.GetBaseException()), TaskContinuationOptions.OnlyOnFaulted);
        }

        void OnDisable()
        {
            if (_stop != null) _stop.Cancel();
            _stop = null;
        }

        void Update()
        {
            ServerEvent e;
            while (_arrived.TryDequeue(out e))
            {
                LastEventId = e.Id;
                if (!e.Type.StartsWith("alarm.", StringComparison.Ordinal)) continue;
                var notice = AlarmNotice.From(e);
                if (e.Type == "alarm.raised") onRaised.Invoke(notice);
                else if (e.Type == "alarm.cleared") onCleared.Invoke(notice);
                else onChanged.Invoke(notice);
                onAny.Invoke(notice);
            }
        }
    }
}
