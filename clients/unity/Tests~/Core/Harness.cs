// A minimal test harness (no NUnit under plain Mono): each test prints PASS or FAIL on a line
// of its own and the run ends with a SUMMARY line; the exit code is the number of failures.
using System;
using System.Collections.Generic;
using System.Globalization;
using System.Threading.Tasks;

namespace Avreg.Tests
{
    public sealed class CheckFailed : Exception
    {
        public CheckFailed(string message) : base(message) { }
    }

    public static class Check
    {
        public static void True(bool condition, string what)
        {
            if (!condition) throw new CheckFailed(what);
        }

        public static void Equal<T>(T expected, T actual, string what)
        {
            if (!EqualityComparer<T>.Default.Equals(expected, actual))
                throw new CheckFailed(what + ": expected <" + expected + "> got <" + actual + ">");
        }

        public static void Near(double expected, double actual, double tolerance, string what)
        {
            if (!(Math.Abs(expected - actual) <= tolerance))
                throw new CheckFailed(what + ": expected " + expected.ToString("R", CultureInfo.InvariantCulture)
                    + " ± " + tolerance.ToString("R", CultureInfo.InvariantCulture) + " got " + actual.ToString("R", CultureInfo.InvariantCulture));
        }

        public static TException Throws<TException>(Action action, string what) where TException : Exception
        {
            try { action(); }
            catch (TException e) { return e; }
            catch (AggregateException e)
            {
                var inner = e.GetBaseException() as TException;
                if (inner != null) return inner;
                throw new CheckFailed(what + ": threw " + e.GetBaseException().GetType().Name + " " + e.GetBaseException().Message);
            }
            catch (Exception e) { throw new CheckFailed(what + ": threw " + e.GetType().Name + " " + e.Message); }
            throw new CheckFailed(what + ": did not throw " + typeof(TException).Name);
        }

        public static async Task<TException> ThrowsAsync<TException>(Func<Task> action, string what) where TException : Exception
        {
            try { await action(); }
            catch (TException e) { return e; }
            catch (Exception e) { throw new CheckFailed(what + ": threw " + e.GetType().Name + " " + e.Message); }
            throw new CheckFailed(what + ": did not throw " + typeof(TException).Name);
        }
    }

    public sealed class Runner
    {
        int _passed, _failed;

        public void Run(string name, Action test)
        {
            Run(name, () => { test(); return Task.FromResult(0); });
        }

        public void Run(string name, Func<Task> test)
        {
            var started = DateTime.UtcNow;
            try
            {
                var task = test();
                if (!task.Wait(TimeSpan.FromSeconds(60))) throw new CheckFailed("timed out after 60 s");
                _passed++;
                Console.WriteLine("PASS " + name + " (" + (DateTime.UtcNow - started).TotalMilliseconds.ToString("F0", CultureInfo.InvariantCulture) + " ms)");
            }
            catch (Exception e)
            {
                _failed++;
                var inner = e is AggregateException ? e.GetBaseException() : e;
                Console.WriteLine("FAIL " + name + ": " + inner.GetType().Name + ": " + inner.Message.Replace('\n', ' '));
                Console.Error.WriteLine(inner.ToString());
            }
        }

        public int Finish()
        {
            Console.WriteLine("SUMMARY passed=" + _passed + " failed=" + _failed);
            return _failed;
        }
    }
}
