-- wrk script: POST the file named by BODY_FILE as CONTENT_TYPE
-- (default application/json; bench/run sets application/cbor for the CBOR body).
local f = assert(io.open(os.getenv("BODY_FILE"), "rb"))
wrk.method = "POST"
wrk.body = f:read("*a")
f:close()
wrk.headers["Content-Type"] = os.getenv("CONTENT_TYPE") or "application/json"

-- one summary line the runner parses: latency percentiles (µs) and counts
done = function(summary, latency, requests)
  local errors = summary.errors.connect + summary.errors.read + summary.errors.write
    + summary.errors.status + summary.errors.timeout
  io.write(string.format(
    "WRK_JSON {\"p50_us\": %d, \"p90_us\": %d, \"p99_us\": %d, \"requests\": %d, \"duration_us\": %d, \"errors\": %d, \"non2xx\": %d}\n",
    latency:percentile(50), latency:percentile(90), latency:percentile(99),
    summary.requests, summary.duration, errors, summary.errors.status))
end
