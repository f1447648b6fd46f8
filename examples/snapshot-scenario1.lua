
wrk.method = "POST"
wrk.headers["Content-Type"] = "application/json"
local f = assert(io.open(os.getenv("DSSE_BENCH_BODY"), "rb"))
wrk.body = f:read("*a")
f:close()
