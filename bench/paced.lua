-- wrk script: WRK_CLIENTS VR clients per wrk thread (wrk -c / -t), each polling WRK_HZ times
-- a second on average, on an open schedule: client i's k-th request is due at a time fixed in
-- advance (a random phase, then think times jittered uniformly in 0.5–1.5 × the period, so the
-- clients are not in lock-step), whatever the server's latency. A connection that is free
-- takes the earliest request due and sends it then (or at once if it is overdue). A server
-- that keeps up answers every request about when it is due; one that cannot builds a backlog:
-- requests go out late ("lag") and fewer are answered than were due.
--
-- The counts are those of a steady window, WRK_WARMUP_S after the first connection asks for
-- its first request and WRK_WINDOW_S long (the run must last longer: the bench adds a tail):
-- `due` = requests of the schedule due in the window, `answered` = responses completed in it.
-- done() prints one line, parsed by bench/photos.py `paced_counts`:
--   paced: due N answered N late_1ms N late_10ms N lag_max_ms X
-- (late_*: requests sent in the window more than 1 / 10 ms after they were due; lag_max_ms the
-- largest such lag.)
-- (The former script, a think time after each answer, offered 1,600/s only to a server of
-- zero latency: its clients waited for each answer, so a slower server was offered less.)
local ffi = require("ffi")
ffi.cdef [[
  typedef struct { long tv_sec; long tv_nsec; } avreg_paced_timespec;
  int clock_gettime(int clk_id, avreg_paced_timespec *tp);
]]
local CLOCK_MONOTONIC = 1
local ts = ffi.new("avreg_paced_timespec")

local function now_ms()
  ffi.C.clock_gettime(CLOCK_MONOTONIC, ts)
  return tonumber(ts.tv_sec) * 1000 + tonumber(ts.tv_nsec) / 1e6
end

local hz = tonumber(os.getenv("WRK_HZ") or "30")
local clients = tonumber(os.getenv("WRK_CLIENTS") or "25")
local warmup = tonumber(os.getenv("WRK_WARMUP_S") or "1") * 1000
local window = tonumber(os.getenv("WRK_WINDOW_S") or "5") * 1000
local period = 1000 / hz

local threads = {}

function setup(thread)
  table.insert(threads, thread)
end

-- per thread (each wrk thread runs its own copy of this script)
local schedule = nil -- due times (ms, monotonic), ascending
local position = 0
local w0, w1 = 0, 0
-- globals, read by done() through thread:get
due, answered, late_1ms, late_10ms, lag_max_ms, calls = 0, 0, 0, 0, 0, 0

function init(args)
  -- threads are initialised one after the other: the nanoseconds differ
  math.randomseed(math.floor((now_ms() % 1e6) * 1000))
end

local function make_schedule(base)
  -- every client's due times up to the window's end plus a margin, merged
  local horizon = base + warmup + window + 5000
  local times = {}
  for _ = 1, clients do
    local t = base + period * math.random()
    while t < horizon do
      times[#times + 1] = t
      t = t + period * (0.5 + math.random())
    end
  end
  table.sort(times)
  w0, w1 = base + warmup, base + warmup + window
  for _, t in ipairs(times) do
    if t >= w0 and t < w1 then
      due = due + 1
    end
  end
  return times
end

function delay()
  local now = now_ms()
  if schedule == nil then
    schedule = make_schedule(now)
  end
  calls = calls + 1
  -- each call after a connection's first one follows a completed response
  if calls > clients and now >= w0 and now < w1 then
    answered = answered + 1
  end
  position = position + 1
  local t = schedule[position]
  if t == nil then
    return 0 -- past the schedule's horizon (the run outlasted it): no pacing
  end
  local lag = now - t
  if now >= w0 and now < w1 then -- a request sent in the window
    if lag > lag_max_ms then
      lag_max_ms = lag
    end
    if lag > 1 then
      late_1ms = late_1ms + 1
      if lag > 10 then
        late_10ms = late_10ms + 1
      end
    end
  end
  if lag >= 0 then
    return 0
  end
  return math.ceil(-lag)
end

function done(summary, latency, requests)
  local sum_due, sum_answered, late1, late10, max_lag = 0, 0, 0, 0, 0
  for _, thread in ipairs(threads) do
    sum_due = sum_due + thread:get("due")
    sum_answered = sum_answered + thread:get("answered")
    late1 = late1 + thread:get("late_1ms")
    late10 = late10 + thread:get("late_10ms")
    max_lag = math.max(max_lag, thread:get("lag_max_ms"))
  end
  io.write(string.format(
    "paced: due %d answered %d late_1ms %d late_10ms %d lag_max_ms %.1f\n",
    sum_due, sum_answered, late1, late10, max_lag))
end
