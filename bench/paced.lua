-- wrk script: each connection is one VR client polling at WRK_HZ requests per second
-- (latency is measured per request; the think time between requests is not counted).
local hz = tonumber(os.getenv("WRK_HZ") or "30")
function delay()
  return math.floor(1000 / hz)
end
