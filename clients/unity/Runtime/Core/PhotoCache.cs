// The latest photo's ETag cache: GET /cameras/{id}/photos/latest answers 304 to a matching
// If-None-Match, so a client polling it keeps its texture and downloads nothing.
using System;
using System.Collections.Generic;

namespace Avreg
{
    public sealed class PhotoCache
    {
        sealed class Entry
        {
            public string ETag, ContentType;
            public byte[] Bytes;
            public LinkedListNode<string> Node;
        }

        readonly Dictionary<string, Entry> _entries = new Dictionary<string, Entry>(StringComparer.Ordinal);
        readonly LinkedList<string> _recent = new LinkedList<string>();
        readonly object _lock = new object();

        /// <summary>How many photos to keep (least recently used go first).</summary>
        public int Capacity = 32;

        public int Count { get { lock (_lock) return _entries.Count; } }

        /// <summary>The ETag to send as If-None-Match for this URL, or null.</summary>
        public string ETagFor(string url)
        {
            lock (_lock)
            {
                Entry e;
                return _entries.TryGetValue(url, out e) ? e.ETag : null;
            }
        }

        /// <summary>Turn an answer into the result: 200 is stored (when it has an ETag) and
        /// Changed; 304 gives back the cached bytes, not Changed. Other statuses throw.</summary>
        public PhotoResult Resolve(string url, HttpResponse response)
        {
            lock (_lock)
            {
                Entry e;
                if (response.Status == 304)
                {
                    if (!_entries.TryGetValue(url, out e))
                        throw new InvalidOperationException("304 for a photo that is not cached: " + url);
                    Touch(e);
                    return new PhotoResult { Bytes = e.Bytes, ETag = e.ETag, ContentType = e.ContentType, Changed = false };
                }
                if (response.Status != 200) throw ApiException.FromResponse(response);
                string etag = response.Header("ETag");
                string type = response.Header("Content-Type");
                if (_entries.TryGetValue(url, out e))
                {
                    _recent.Remove(e.Node);
                    _entries.Remove(url);
                }
                if (!string.IsNullOrEmpty(etag) && Capacity > 0)
                {
                    e = new Entry { ETag = etag, ContentType = type, Bytes = response.Body };
                    e.Node = _recent.AddFirst(url);
                    _entries[url] = e;
                    while (_entries.Count > Capacity)
                    {
                        string oldest = _recent.Last.Value;
                        _recent.RemoveLast();
                        _entries.Remove(oldest);
                    }
                }
                return new PhotoResult { Bytes = response.Body, ETag = etag, ContentType = type, Changed = true };
            }
        }

        void Touch(Entry e)
        {
            _recent.Remove(e.Node);
            _recent.AddFirst(e.Node);
        }

        public void Clear()
        {
            lock (_lock) { _entries.Clear(); _recent.Clear(); }
        }
    }
}
