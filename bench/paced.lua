-- wrk script: each connection is one VR client polling at WRK_HZ requests per second on
-- average (latency is measured per request; the think time between requests is not
-- counted). The think time is jittered (uniform 0.5–1.5 × the period) so that the clients
-- do not fire in lock-step bursts, as real, independently started clients do not.
local hz = tonumber(os.getenv("WRK_HZ") or "30")
local period = 1000 / hz

function init(args)
  math.randomseed(os.time() + math.floor(os.clock() * 1e6))
end

function delay()
  return math.floor(period * (0.5 + math.random()))
end
