-- wrk script for scripts/load.sh. With an argument (a file of JSON bodies, one per line) it POSTs them to
-- /v1/action in turn; without one it GETs the URL as given. Either way it ends with one parseable line.
local requests = {}
local next_index = 0

function init(args)
  if args[1] then
    for line in io.lines(args[1]) do
      requests[#requests + 1] = wrk.format("POST", "/v1/action", { ["Content-Type"] = "application/json" }, line)
    end
  end
end

function request()
  if #requests == 0 then
    return wrk.format()
  end
  next_index = next_index % #requests + 1
  return requests[next_index]
end

function done(summary, latency, _)
  local e = summary.errors
  io.write(string.format("WRK rps=%.1f requests=%d non2xx=%d socket_errors=%d p50_us=%d p99_us=%d p999_us=%d\n",
    summary.requests / (summary.duration / 1e6), summary.requests, e.status,
    e.connect + e.read + e.write + e.timeout,
    latency:percentile(50), latency:percentile(99), latency:percentile(99.9)))
end
