// A small JSON reader/writer (RFC 8259) for the client core: Unity's JsonUtility is Unity-only
// and cannot read the API's optional and nested fields, and the package takes no dependency
// beyond UnityEngine and .NET Standard 2.1. Numbers are read as double (the API's ids fit in
// 2^53); objects keep their member order.
using System;
using System.Collections.Generic;
using System.Globalization;
using System.Text;

namespace Avreg
{
    public enum JsonKind { Null, Bool, Number, String, Array, Object }

    /// <summary>A parsed JSON value. Missing members read as <see cref="Null"/>, so
    /// <c>v["a"]["b"].IsNull</c> never throws.</summary>
    public sealed class JsonValue
    {
        public static readonly JsonValue Null = new JsonValue(JsonKind.Null);

        public readonly JsonKind Kind;
        readonly bool _bool;
        readonly double _number;
        readonly string _string;
        readonly List<JsonValue> _items;
        readonly List<KeyValuePair<string, JsonValue>> _members;
        readonly Dictionary<string, JsonValue> _index;

        JsonValue(JsonKind kind)
        {
            Kind = kind;
            if (kind == JsonKind.Array) _items = new List<JsonValue>();
            if (kind == JsonKind.Object)
            {
                _members = new List<KeyValuePair<string, JsonValue>>();
                _index = new Dictionary<string, JsonValue>(StringComparer.Ordinal);
            }
        }

        public static JsonValue FromBool(bool b) { return new JsonValue(JsonKind.Bool, b, 0, null); }
        public static JsonValue FromNumber(double d) { return new JsonValue(JsonKind.Number, false, d, null); }
        public static JsonValue FromString(string s)
        {
            if (s == null) return Null;
            return new JsonValue(JsonKind.String, false, 0, s);
        }
        public static JsonValue NewArray() { return new JsonValue(JsonKind.Array); }
        public static JsonValue NewObject() { return new JsonValue(JsonKind.Object); }

        JsonValue(JsonKind kind, bool b, double d, string s)
        {
            Kind = kind; _bool = b; _number = d; _string = s;
        }

        public bool IsNull { get { return Kind == JsonKind.Null; } }

        public JsonValue this[string key]
        {
            get
            {
                JsonValue v;
                if (Kind == JsonKind.Object && _index.TryGetValue(key, out v)) return v;
                return Null;
            }
        }

        public JsonValue this[int i]
        {
            get { return Kind == JsonKind.Array && i >= 0 && i < _items.Count ? _items[i] : Null; }
        }

        public bool Has(string key) { return Kind == JsonKind.Object && _index.ContainsKey(key); }

        public int Count
        {
            get
            {
                if (Kind == JsonKind.Array) return _items.Count;
                if (Kind == JsonKind.Object) return _members.Count;
                return 0;
            }
        }

        public IList<JsonValue> Items
        {
            get { return Kind == JsonKind.Array ? (IList<JsonValue>)_items.AsReadOnly() : new JsonValue[0]; }
        }

        public IList<KeyValuePair<string, JsonValue>> Members
        {
            get
            {
                return Kind == JsonKind.Object
                    ? (IList<KeyValuePair<string, JsonValue>>)_members.AsReadOnly()
                    : new KeyValuePair<string, JsonValue>[0];
            }
        }

        public JsonValue Add(JsonValue item)
        {
            if (Kind != JsonKind.Array) throw new InvalidOperationException("not an array");
            _items.Add(item ?? Null);
            return this;
        }

        public JsonValue Set(string key, JsonValue value)
        {
            if (Kind != JsonKind.Object) throw new InvalidOperationException("not an object");
            value = value ?? Null;
            if (_index.ContainsKey(key))
            {
                for (int i = 0; i < _members.Count; i++)
                    if (_members[i].Key == key) _members[i] = new KeyValuePair<string, JsonValue>(key, value);
            }
            else
            {
                _members.Add(new KeyValuePair<string, JsonValue>(key, value));
            }
            _index[key] = value;
            return this;
        }

        public JsonValue Set(string key, string value) { return Set(key, FromString(value)); }
        public JsonValue Set(string key, double value) { return Set(key, FromNumber(value)); }
        public JsonValue Set(string key, bool value) { return Set(key, FromBool(value)); }

        /// <summary>The number; <paramref name="fallback"/> when absent or null.</summary>
        public double AsDouble(double fallback = double.NaN)
        {
            return Kind == JsonKind.Number ? _number : fallback;
        }

        public long AsLong(long fallback = 0)
        {
            return Kind == JsonKind.Number ? (long)Math.Round(_number) : fallback;
        }

        public int AsInt(int fallback = 0)
        {
            return Kind == JsonKind.Number ? (int)Math.Round(_number) : fallback;
        }

        public int? AsNullableInt()
        {
            if (Kind == JsonKind.Number) return (int)Math.Round(_number);
            return null;
        }

        public bool AsBool(bool fallback = false) { return Kind == JsonKind.Bool ? _bool : fallback; }

        public string AsString(string fallback = null)
        {
            return Kind == JsonKind.String ? _string : fallback;
        }

        public override string ToString() { return Json.Serialize(this); }
    }

    /// <summary>Thrown on malformed JSON, with the character offset.</summary>
    public sealed class JsonParseException : FormatException
    {
        public readonly int Position;
        public JsonParseException(string message, int position)
            : base(message + " at character " + position.ToString(CultureInfo.InvariantCulture))
        {
            Position = position;
        }
    }

    public static class Json
    {
        const int MaxDepth = 256;

        public static JsonValue Parse(string text)
        {
            if (text == null) throw new ArgumentNullException("text");
            var p = new Parser(text);
            p.SkipWhitespace();
            var value = p.ReadValue(0);
            p.SkipWhitespace();
            if (p.Pos != text.Length) throw new JsonParseException("trailing characters", p.Pos);
            return value;
        }

        public static JsonValue Parse(byte[] utf8)
        {
            return Parse(Encoding.UTF8.GetString(utf8 ?? new byte[0]));
        }

        public static string Serialize(JsonValue value)
        {
            var sb = new StringBuilder();
            Write(sb, value ?? JsonValue.Null);
            return sb.ToString();
        }

        static void Write(StringBuilder sb, JsonValue v)
        {
            switch (v.Kind)
            {
                case JsonKind.Null: sb.Append("null"); break;
                case JsonKind.Bool: sb.Append(v.AsBool() ? "true" : "false"); break;
                case JsonKind.Number:
                    double d = v.AsDouble();
                    if (double.IsNaN(d) || double.IsInfinity(d))
                        throw new ArgumentException("JSON has no NaN or infinity");
                    sb.Append(d.ToString("R", CultureInfo.InvariantCulture));
                    break;
                case JsonKind.String: WriteString(sb, v.AsString()); break;
                case JsonKind.Array:
                    sb.Append('[');
                    for (int i = 0; i < v.Count; i++)
                    {
                        if (i > 0) sb.Append(',');
                        Write(sb, v[i]);
                    }
                    sb.Append(']');
                    break;
                default:
                    sb.Append('{');
                    bool first = true;
                    foreach (var m in v.Members)
                    {
                        if (!first) sb.Append(',');
                        first = false;
                        WriteString(sb, m.Key);
                        sb.Append(':');
                        Write(sb, m.Value);
                    }
                    sb.Append('}');
                    break;
            }
        }

        public static void WriteString(StringBuilder sb, string s)
        {
            sb.Append('"');
            foreach (char c in s)
            {
                switch (c)
                {
                    case '"': sb.Append("\\\""); break;
                    case '\\': sb.Append("\\\\"); break;
                    case '\n': sb.Append("\\n"); break;
                    case '\r': sb.Append("\\r"); break;
                    case '\t': sb.Append("\\t"); break;
                    case '\b': sb.Append("\\b"); break;
                    case '\f': sb.Append("\\f"); break;
                    default:
                        if (c < 0x20)
                            sb.Append("\\u").Append(((int)c).ToString("x4", CultureInfo.InvariantCulture));
                        else
                            sb.Append(c);
                        break;
                }
            }
            sb.Append('"');
        }

        sealed class Parser
        {
            readonly string _s;
            public int Pos;

            public Parser(string s) { _s = s; }

            public void SkipWhitespace()
            {
                while (Pos < _s.Length)
                {
                    char c = _s[Pos];
                    if (c == ' ' || c == '\t' || c == '\n' || c == '\r') Pos++;
                    else break;
                }
            }

            JsonParseException Error(string message) { return new JsonParseException(message, Pos); }

            public JsonValue ReadValue(int depth)
            {
                if (depth > MaxDepth) throw Error("nested too deeply");
                if (Pos >= _s.Length) throw Error("unexpected end");
                char c = _s[Pos];
                switch (c)
                {
                    case '{': return ReadObject(depth);
                    case '[': return ReadArray(depth);
                    case '"': return JsonValue.FromString(ReadString());
                    case 't': Expect("true"); return JsonValue.FromBool(true);
                    case 'f': Expect("false"); return JsonValue.FromBool(false);
                    case 'n': Expect("null"); return JsonValue.Null;
                    default:
                        if (c == '-' || (c >= '0' && c <= '9')) return ReadNumber();
                        throw Error("unexpected character '" + c + "'");
                }
            }

            void Expect(string word)
            {
                if (string.CompareOrdinal(_s, Pos, word, 0, word.Length) != 0) throw Error("invalid literal");
                Pos += word.Length;
            }

            JsonValue ReadObject(int depth)
            {
                var obj = JsonValue.NewObject();
                Pos++;
                SkipWhitespace();
                if (Pos < _s.Length && _s[Pos] == '}') { Pos++; return obj; }
                while (true)
                {
                    SkipWhitespace();
                    if (Pos >= _s.Length || _s[Pos] != '"') throw Error("expected a member name");
                    string key = ReadString();
                    SkipWhitespace();
                    if (Pos >= _s.Length || _s[Pos] != ':') throw Error("expected ':'");
                    Pos++;
                    SkipWhitespace();
                    obj.Set(key, ReadValue(depth + 1));
                    SkipWhitespace();
                    if (Pos >= _s.Length) throw Error("unterminated object");
                    if (_s[Pos] == ',') { Pos++; continue; }
                    if (_s[Pos] == '}') { Pos++; return obj; }
                    throw Error("expected ',' or '}'");
                }
            }

            JsonValue ReadArray(int depth)
            {
                var arr = JsonValue.NewArray();
                Pos++;
                SkipWhitespace();
                if (Pos < _s.Length && _s[Pos] == ']') { Pos++; return arr; }
                while (true)
                {
                    SkipWhitespace();
                    arr.Add(ReadValue(depth + 1));
                    SkipWhitespace();
                    if (Pos >= _s.Length) throw Error("unterminated array");
                    if (_s[Pos] == ',') { Pos++; continue; }
                    if (_s[Pos] == ']') { Pos++; return arr; }
                    throw Error("expected ',' or ']'");
                }
            }

            string ReadString()
            {
                Pos++; // opening quote
                var sb = new StringBuilder();
                while (true)
                {
                    if (Pos >= _s.Length) throw Error("unterminated string");
                    char c = _s[Pos++];
                    if (c == '"') return sb.ToString();
                    if (c < 0x20) throw Error("control character in string");
                    if (c != '\\') { sb.Append(c); continue; }
                    if (Pos >= _s.Length) throw Error("unterminated escape");
                    char e = _s[Pos++];
                    switch (e)
                    {
                        case '"': sb.Append('"'); break;
                        case '\\': sb.Append('\\'); break;
                        case '/': sb.Append('/'); break;
                        case 'b': sb.Append('\b'); break;
                        case 'f': sb.Append('\f'); break;
                        case 'n': sb.Append('\n'); break;
                        case 'r': sb.Append('\r'); break;
                        case 't': sb.Append('\t'); break;
                        case 'u':
                            if (Pos + 4 > _s.Length) throw Error("short \\u escape");
                            int code;
                            if (!int.TryParse(_s.Substring(Pos, 4), NumberStyles.AllowHexSpecifier,
                                    CultureInfo.InvariantCulture, out code))
                                throw Error("bad \\u escape");
                            sb.Append((char)code); // surrogate pairs arrive as two escapes
                            Pos += 4;
                            break;
                        default: throw Error("bad escape");
                    }
                }
            }

            JsonValue ReadNumber()
            {
                int start = Pos;
                if (_s[Pos] == '-') Pos++;
                if (Pos >= _s.Length) throw Error("bad number");
                if (_s[Pos] == '0') Pos++;
                else if (_s[Pos] >= '1' && _s[Pos] <= '9') { while (Pos < _s.Length && _s[Pos] >= '0' && _s[Pos] <= '9') Pos++; }
                else throw Error("bad number");
                if (Pos < _s.Length && _s[Pos] == '.')
                {
                    Pos++;
                    int digits = Pos;
                    while (Pos < _s.Length && _s[Pos] >= '0' && _s[Pos] <= '9') Pos++;
                    if (Pos == digits) throw Error("bad fraction");
                }
                if (Pos < _s.Length && (_s[Pos] == 'e' || _s[Pos] == 'E'))
                {
                    Pos++;
                    if (Pos < _s.Length && (_s[Pos] == '+' || _s[Pos] == '-')) Pos++;
                    int digits = Pos;
                    while (Pos < _s.Length && _s[Pos] >= '0' && _s[Pos] <= '9') Pos++;
                    if (Pos == digits) throw Error("bad exponent");
                }
                double d;
                if (!double.TryParse(_s.Substring(start, Pos - start), NumberStyles.Float,
                        CultureInfo.InvariantCulture, out d))
                    throw new JsonParseException("bad number", start);
                return JsonValue.FromNumber(d);
            }
        }
    }
}
