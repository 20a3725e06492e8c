// RFC 9457 problem+json answers as exceptions: the API names the offending field in
// errors[].field (DESIGN §6), and so does the exception's message.
using System;
using System.Collections.Generic;
using System.Globalization;
using System.Text;

namespace Avreg
{
    public sealed class FieldError
    {
        public readonly string Field;
        public readonly string Message;
        public FieldError(string field, string message) { Field = field; Message = message; }
    }

    public sealed class ApiException : Exception
    {
        public readonly int Status;
        public readonly string Type;
        public readonly string Title;
        public readonly string Detail;
        public readonly IList<FieldError> Errors;
        /// <summary>Seconds from Retry-After (429/503), or null.</summary>
        public readonly int? RetryAfterSeconds;

        public ApiException(int status, string type, string title, string detail,
            IList<FieldError> errors, int? retryAfterSeconds = null)
            : base(Describe(status, title, detail, errors))
        {
            Status = status;
            Type = type;
            Title = title;
            Detail = detail;
            Errors = errors ?? new List<FieldError>();
            RetryAfterSeconds = retryAfterSeconds;
        }

        /// <summary>True when the API named this field among the errors.</summary>
        public bool HasField(string field)
        {
            foreach (var e in Errors) if (e.Field == field) return true;
            return false;
        }

        static string Describe(int status, string title, string detail, IList<FieldError> errors)
        {
            var sb = new StringBuilder();
            sb.Append(status.ToString(CultureInfo.InvariantCulture)).Append(' ').Append(title ?? "error");
            if (!string.IsNullOrEmpty(detail)) sb.Append(": ").Append(detail);
            if (errors != null)
                foreach (var e in errors) sb.Append(" [").Append(e.Field).Append(": ").Append(e.Message).Append(']');
            return sb.ToString();
        }

        /// <summary>The exception for a non-2xx answer: its problem+json when it has one,
        /// else a problem made from the status line.</summary>
        public static ApiException FromResponse(HttpResponse response)
        {
            JsonValue body = JsonValue.Null;
            string contentType = response.Header("Content-Type") ?? "";
            if (response.Body != null && response.Body.Length > 0 && contentType.Contains("json"))
            {
                try { body = Json.Parse(response.Body); }
                catch (JsonParseException) { body = JsonValue.Null; }
            }
            var errors = new List<FieldError>();
            foreach (var e in body["errors"].Items)
                errors.Add(new FieldError(e["field"].AsString(""), e["message"].AsString("")));
            int? retry = null;
            int seconds;
            string ra = response.Header("Retry-After");
            if (ra != null && int.TryParse(ra.Trim(), NumberStyles.Integer, CultureInfo.InvariantCulture, out seconds))
                retry = seconds;
            return new ApiException(
                response.Status,
                body["type"].AsString("about:blank"),
                body["title"].AsString("HTTP " + response.Status.ToString(CultureInfo.InvariantCulture)),
                body["detail"].AsString(null),
                errors,
                retry);
        }
    }
}
