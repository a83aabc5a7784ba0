"""Cached-tile throughput and latency: `treeon serve` beside nginx serving the very same bytes
as static files, under one load generator (wrk), side by side in one run
(docs/benchmarks.md, "Cached tiles against nginx"). `make bench-serve` runs it.

    python3 tests/bench/serve.py [--bin target/release/treeon] [--duration 10] [--connections 8]

What it does, in order:
1. starts `treeon serve` on the demo region with a fresh cache (its own data dir under
   --work; the region is generated there once and reused), pinned to --server-cpu;
2. reads tileset.json and requests every content tile in every format (las, laz, glb, json),
   identity and, for the compressible ones, gzip and br: every tile is computed once and then
   cached (the compressed variants too);
3. writes each response's bytes as a static file (x.las, x.las.gz, x.las.br) under an nginx
   root and starts nginx (Debian's, with gzip_static and, when installed, brotli_static) with
   a config of its own on loopback, as a child process with its own temporary folders, also
   pinned to --server-cpu, one worker;
4. checks that both serve the same bytes for every URL and encoding;
5. runs wrk (pinned to --client-cpu, one thread, fixed connections and duration, a Lua
   script rotating over the URL list) against both servers, scenario by scenario, treeon
   then nginx; revalidations send each URL's own ETag in If-None-Match (304s);
6. prints a Markdown table (req/s, p50, p99 per server, ratio treeon/nginx) and writes the
   numbers to WORK/results.json. Both servers are stopped at the end, whatever happens.

Only the Python standard library; wrk, nginx and taskset (util-linux) must be on PATH.
"""

import argparse
import gzip
import hashlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FORMATS = ["las", "laz", "glb", "json"]
COMPRESSIBLE = ["las", "glb", "json"]
MIME = {
    "las": "application/vnd.las",
    "laz": "application/vnd.laszip",
    "glb": "model/gltf-binary",
    "json": "application/geo+json",
}
BROTLI_MODULE = Path("/usr/lib/nginx/modules/ngx_http_brotli_static_module.so")

WRK_LUA = r"""
-- Rotates over the URLs in BENCH_PATHS (one per line: path, then optionally a tab and the
-- If-None-Match value); BENCH_ENCODING is sent as Accept-Encoding when set.
local entries = {}
for line in io.lines(os.getenv("BENCH_PATHS")) do
  local path, inm = line:match("^([^\t]+)\t?(.*)$")
  if path then entries[#entries + 1] = {path, inm} end
end
local encoding = os.getenv("BENCH_ENCODING") or ""
local i = 0
function init(args)
  math.randomseed(os.time() + tonumber(tostring({}):match("0x(%x+)") or "0", 16) % 1000)
  i = math.random(#entries) - 1
end
function request()
  i = i % #entries + 1
  local e = entries[i]
  local headers = {}
  if encoding ~= "" then headers["Accept-Encoding"] = encoding end
  if e[2] ~= "" then headers["If-None-Match"] = e[2] end
  return wrk.format("GET", e[1], headers)
end
function done(summary, latency, requests)
  local err = summary.errors
  io.write(string.format(
    'BENCH {"requests": %d, "duration_us": %d, "bytes": %d, "p50_us": %d, "p90_us": %d, ' ..
    '"p99_us": %d, "max_us": %d, "errors": {"status": %d, "connect": %d, "read": %d, ' ..
    '"write": %d, "timeout": %d}}\n',
    summary.requests, summary.duration, summary.bytes, latency:percentile(50),
    latency:percentile(90), latency:percentile(99), latency.max, err.status, err.connect,
    err.read, err.write, err.timeout))
end
"""


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get(url, headers=None):
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=300) as r:
            return r.status, {k.lower(): v for k, v in r.headers.items()}, r.read()
    except urllib.error.HTTPError as e:
        return e.code, {k.lower(): v for k, v in e.headers.items()}, e.read()


def pinned(cpu, cmd):
    return (["taskset", "-c", cpu] if cpu != "" else []) + cmd


def start_treeon(args, data_dir, log):
    cmd = pinned(args.server_cpu, [str(args.bin), "serve", "--listen", "127.0.0.1:0", "--data-dir", str(data_dir)]
                 + args.serve_arg)
    env = dict(os.environ)
    env.setdefault("TREEON_LOG", "info")  # the server's default
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=open(log, "w"), text=True, env=env)
    deadline = time.time() + 600
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
        m = re.search(r"listening on (http://[^/\s]+)", line)
        if m:
            return proc, m.group(1)
    proc.kill()
    sys.exit("treeon did not start:\n" + Path(log).read_text())


def nginx_config(tmp, root, port):
    brotli = BROTLI_MODULE.exists()
    types = "\n".join(f"        {m} {ext};" for ext, m in MIME.items())
    temps = "\n".join(f"    {k}_temp_path {tmp}/{k};" for k in ["client_body", "proxy", "fastcgi", "uwsgi", "scgi"])
    return brotli, f"""{f"load_module {BROTLI_MODULE};" if brotli else ""}
daemon off;
worker_processes 1;
pid {tmp}/nginx.pid;
error_log {tmp}/error.log warn;
events {{ worker_connections 1024; }}
http {{
    access_log off;
    sendfile on;
    tcp_nopush on;
    tcp_nodelay on;
    keepalive_timeout 65;
    keepalive_requests 100000000;
    open_file_cache max=10000 inactive=60s;
    types {{
{types}
    }}
    default_type application/octet-stream;
{temps}
    gzip_static on;
    gzip_vary on;
    {"brotli_static on;" if brotli else ""}
    server {{
        listen 127.0.0.1:{port};
        root {root};
        location / {{ }}
    }}
}}
"""


def start_nginx(args, tmp, root):
    port = free_port()
    brotli, conf = nginx_config(tmp, root, port)
    (tmp / "nginx.conf").write_text(conf)
    cmd = pinned(args.server_cpu, [args.nginx, "-p", str(tmp), "-c", str(tmp / "nginx.conf"), "-e", str(tmp / "error.log")])
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(tmp / "stderr.log", "w"))
    url = f"http://127.0.0.1:{port}"
    for _ in range(100):
        try:
            get(url + "/")
            return proc, url, brotli
        except (urllib.error.URLError, ConnectionError):
            if proc.poll() is not None:
                break
            time.sleep(0.1)
    sys.exit("nginx did not start:\n" + (tmp / "stderr.log").read_text() + (tmp / "error.log").read_text())


def stop(proc, sig=signal.SIGTERM, name=""):
    if proc and proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def wrk(args, lua, url, paths_file, encoding):
    env = dict(os.environ, BENCH_PATHS=str(paths_file), BENCH_ENCODING=encoding or "")
    cmd = pinned(args.client_cpu, ["wrk", "-t", str(args.threads), "-c", str(args.connections),
                                   "-d", f"{args.duration}s", "--latency", "-s", str(lua), url])
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=args.duration + 120)
    m = re.search(r"^BENCH (\{.*\})$", out.stdout, re.M)
    if out.returncode != 0 or not m:
        sys.exit(f"wrk failed ({out.returncode}):\n{out.stdout}\n{out.stderr}")
    r = json.loads(m.group(1))
    r["rps"] = r["requests"] / (r["duration_us"] / 1e6)
    r["mb_per_s"] = r["bytes"] / (r["duration_us"] / 1e6) / 1e6
    return r


def metrics(url):
    _, _, body = get(url + "/metrics")
    values = {}
    for line in body.decode().splitlines():
        if line and not line.startswith("#"):
            k, _, v = line.rpartition(" ")
            values[k] = float(v)
    return values


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bin", type=Path, default=Path(os.environ.get("TREEON_BIN", ROOT / "target" / "release" / "treeon")))
    p.add_argument("--nginx", default=shutil.which("nginx") or "/usr/sbin/nginx")
    p.add_argument("--work", type=Path, default=ROOT / "target" / "bench-serve")
    p.add_argument("--duration", type=int, default=10, help="seconds per scenario and server")
    p.add_argument("--connections", type=int, default=8)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--server-cpu", default="0", help="CPU list both servers are pinned to ('' = none)")
    p.add_argument("--client-cpu", default="1", help="CPU list wrk is pinned to ('' = none)")
    p.add_argument("--serve-arg", action="append", default=[], help="extra `treeon serve` argument (repeatable)")
    p.add_argument("--scenarios", default="", help="comma-separated subset of scenario names")
    args = p.parse_args()
    if not args.bin.exists():
        sys.exit(f"{args.bin} missing: build it first (make bench-serve does)")
    for tool in ["wrk", "taskset"]:
        if not shutil.which(tool):
            sys.exit(f"{tool} not found (make bench-serve installs it)")
    if os.cpu_count() and os.cpu_count() < 2:
        args.server_cpu = args.client_cpu = ""

    args.work.mkdir(parents=True, exist_ok=True)
    data_dir = args.work / "data"
    shutil.rmtree(data_dir / "cache", ignore_errors=True)  # every tile starts cold
    tmp = Path(tempfile.mkdtemp(prefix="treeon-bench-serve-"))
    os.chmod(tmp, 0o755)  # nginx's workers (run as nobody under root) read the files
    treeon = nginx = None
    try:
        treeon, turl = start_treeon(args, data_dir, args.work / "treeon.stderr.log")
        # Every content tile of the tileset, every format: computed once, then cached.
        status, _, body = get(turl + "/tileset.json")
        assert status == 200, body[:300]
        uris = sorted(set(re.findall(r'"uri"\s*:\s*"([^"]+\.glb)"', body.decode())))
        tiles = [u.rsplit(".", 1)[0] for u in uris]
        tiles = ["/" + t.lstrip("/") for t in tiles]
        assert tiles, "no content tiles in tileset.json"
        root = tmp / "root"
        t0 = time.perf_counter()
        sizes = {f: [] for f in FORMATS}
        etags = {}
        for t in tiles:
            for f in FORMATS:
                path = f"{t}.{f}"
                status, h, plain = get(turl + path)
                assert status == 200, (path, status, plain[:200])
                etags[path] = h["etag"]
                sizes[f].append(len(plain))
                target = root / path.lstrip("/")
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes(plain)
                if f in COMPRESSIBLE:
                    for enc, suffix in [("gzip", ".gz"), ("br", ".br")]:
                        status, he, packed = get(turl + path, {"Accept-Encoding": enc})
                        assert status == 200, (path, enc, status)
                        if he.get("content-encoding") != enc:
                            # Not smaller compressed (an empty tile): identity, as nginx
                            # without a .gz/.br beside the file.
                            assert packed == plain and "content-encoding" not in he, (path, enc, he)
                            continue
                        if enc == "gzip":
                            assert gzip.decompress(packed) == plain, path
                        Path(str(target) + suffix).write_bytes(packed)
        warm_s = time.perf_counter() - t0
        warm = metrics(turl)
        nginx, nurl, brotli = start_nginx(args, tmp, root)

        scenarios = []
        for f in FORMATS:
            scenarios.append((f, f, None, False))
        for f in COMPRESSIBLE:
            scenarios.append((f"{f} gzip", f, "gzip", False))
        if brotli:
            for f in COMPRESSIBLE:
                scenarios.append((f"{f} br", f, "br", False))
        scenarios.append(("all formats", None, None, False))
        scenarios.append(("304 revalidation (all formats)", None, None, True))
        if args.scenarios:
            keep = {s.strip() for s in args.scenarios.split(",")}
            scenarios = [s for s in scenarios if s[0] in keep]

        # Same bytes, same encodings, from both, for every URL of every scenario.
        checked = 0
        for _, f, enc, _ in scenarios:
            for t in tiles:
                for ff in [f] if f else FORMATS:
                    path = f"{t}.{ff}"
                    hdr = {"Accept-Encoding": enc} if enc else {}
                    st1, h1, b1 = get(turl + path, hdr)
                    st2, h2, b2 = get(nurl + path, hdr)
                    assert st1 == st2 == 200, (path, st1, st2)
                    assert b1 == b2, f"{path} ({enc}): treeon and nginx differ"
                    assert h1.get("content-encoding") == h2.get("content-encoding"), (path, enc, h1, h2)
                    assert h1["content-type"] == h2["content-type"], (path, h1["content-type"], h2["content-type"])
                    checked += 1
        lua = tmp / "rotate.lua"
        lua.write_text(WRK_LUA)
        results = []
        for name, f, enc, revalidate in scenarios:
            row = {"scenario": name}
            for server, url in [("treeon", turl), ("nginx", nurl)]:
                lines = []
                for t in tiles:
                    for ff in [f] if f else FORMATS:
                        path = f"{t}.{ff}"
                        if revalidate:
                            _, h, _ = get(url + path)
                            st, _, _ = get(url + path, {"If-None-Match": h["etag"]})
                            assert st == 304, (server, path, st)
                            lines.append(f"{path}\t{h['etag']}")
                        else:
                            lines.append(path)
                paths_file = tmp / f"paths-{server}.txt"
                paths_file.write_text("\n".join(lines) + "\n")
                r = wrk(args, lua, url, paths_file, enc)
                row[server] = r
                print(f"  {name:32} {server:6} {r['rps']:9.0f} req/s  p50 {r['p50_us'] / 1e3:6.2f} ms  "
                      f"p99 {r['p99_us'] / 1e3:6.2f} ms  {r['mb_per_s']:7.1f} MB/s  errors {r['errors']}",
                      file=sys.stderr, flush=True)
            row["ratio"] = row["treeon"]["rps"] / max(row["nginx"]["rps"], 1e-9)
            results.append(row)
        after = metrics(turl)
    finally:
        stop(treeon)
        stop(nginx, signal.SIGQUIT)
        stop(nginx)

    hits = sum(v for k, v in after.items() if k.startswith("treeon_cache_requests_total") and 'result="hit"' in k)
    computed = sum(v for k, v in after.items() if k.startswith("treeon_tiles_computed_total"))
    computed_warm = sum(v for k, v in warm.items() if k.startswith("treeon_tiles_computed_total"))
    version = subprocess.run([str(args.bin), "--version"], capture_output=True, text=True).stdout.strip()
    nginx_version = subprocess.run([args.nginx, "-v"], capture_output=True, text=True).stderr.strip()
    wrk_version = subprocess.run(["wrk", "-v"], capture_output=True, text=True).stdout.splitlines()[0]
    print(f"\n{version}; {nginx_version}; {wrk_version}; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    print(f"demo region: {len(tiles)} content tiles × {len(FORMATS)} formats; mean bytes "
          + ", ".join(f"{f} {sum(s) / len(s):.0f}" for f, s in sizes.items())
          + f"; warmed in {warm_s:.1f} s ({computed_warm:.0f} tiles computed); {checked} URL × encoding pairs byte-identical")
    print(f"wrk: {args.threads} thread(s), {args.connections} connections, {args.duration} s per row, keep-alive; "
          f"servers pinned to CPU {args.server_cpu or 'any'} (nginx: 1 worker, sendfile, open_file_cache, gzip_static"
          f"{', brotli_static' if brotli else ''}), wrk to CPU {args.client_cpu or 'any'}")
    print(f"treeon after the run: {hits:.0f} cache hits, {computed - computed_warm:.0f} tiles computed under load\n")
    print("| scenario | treeon req/s | p50 ms | p99 ms | nginx req/s | p50 ms | p99 ms | treeon/nginx |")
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        t, n = r["treeon"], r["nginx"]
        print(f"| {r['scenario']} | {t['rps']:.0f} | {t['p50_us'] / 1e3:.2f} | {t['p99_us'] / 1e3:.2f} | "
              f"{n['rps']:.0f} | {n['p50_us'] / 1e3:.2f} | {n['p99_us'] / 1e3:.2f} | {100 * r['ratio']:.0f} % |")
    bad = [r["scenario"] for r in results for s in ("treeon", "nginx") if any(r[s]["errors"].values())]
    if bad:
        print(f"\nerrors (non-2xx/3xx, socket) in: {', '.join(sorted(set(bad)))}")
    (args.work / "results.json").write_text(json.dumps({
        "treeon": version, "nginx": nginx_version, "wrk": wrk_version,
        "connections": args.connections, "threads": args.threads, "duration_s": args.duration,
        "server_cpu": args.server_cpu, "client_cpu": args.client_cpu, "tiles": len(tiles),
        "results": results}, indent=1))
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
