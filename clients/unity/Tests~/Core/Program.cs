// mono AvregCoreTests.exe unit
// mono AvregCoreTests.exe live --base-url URL --viewer-token T --operator-token T --alarm-id N
// mono AvregCoreTests.exe bench --base-url URL --viewer-token T --operator-token T [--cycles N --photos N]
using System;
using System.Collections.Generic;
using System.Globalization;

namespace Avreg.Tests
{
    public static class Program
    {
        public static int Main(string[] args)
        {
            var opts = new Dictionary<string, string>();
            for (int i = 1; i + 1 < args.Length; i += 2) opts[args[i].TrimStart('-')] = args[i + 1];
            var runner = new Runner();
            string mode = args.Length > 0 ? args[0] : "unit";
            if (mode == "unit" || mode == "all") UnitTests.RunAll(runner);
            if (mode == "live" || mode == "all")
            {
                string[] needed = { "base-url", "viewer-token", "operator-token", "alarm-id" };
                foreach (var n in needed)
                    if (!opts.ContainsKey(n)) { Console.Error.WriteLine("missing --" + n); return 100; }
                LiveTests.RunAll(runner, opts["base-url"], opts["viewer-token"], opts["operator-token"],
                    int.Parse(opts["alarm-id"], CultureInfo.InvariantCulture));
            }
            if (mode == "bench")
            {
                string[] needed = { "base-url", "viewer-token", "operator-token" };
                foreach (var n in needed)
                    if (!opts.ContainsKey(n)) { Console.Error.WriteLine("missing --" + n); return 100; }
                string cycles, photos;
                Bench.Run(opts["base-url"], opts["viewer-token"], opts["operator-token"],
                    int.Parse(opts.TryGetValue("cycles", out cycles) ? cycles : "20", CultureInfo.InvariantCulture),
                    int.Parse(opts.TryGetValue("photos", out photos) ? photos : "50", CultureInfo.InvariantCulture)).Wait();
                return 0;
            }
            return runner.Finish();
        }
    }
}
