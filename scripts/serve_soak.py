#!/usr/bin/env python3
"""`graspmolmo serve` under abuse (issue #35 item 3; docs/service.md, "Slow and abusive clients").

Starts the server on the pointer fixture model (or --model) and runs, one after the other:
  load       wrk: predict requests on the sample scene, and /healthz, at once
  slowloris  connections trickling a request head a header a second, beside predict load
  slow-body  predict bodies trickled 100 bytes a second
  idle       many more idle connections than --max-connections
  oversized  request heads over 64 KiB
  malformed  garbage, truncated and deeply nested JSON
  drain      a burst of 10x the queue, then SIGTERM while it is in flight
Throughout, a probe asks /healthz every 250 ms on a new connection and the server's RSS is
sampled every 50 ms. Every answer is tallied by status: a phase passes when each status is one
its abuse is documented to get, the probe never failed for longer than one --header-timeout,
and the server is alive (after the drain: exited 0). Prints a table (or --json) and exits 1 on a
failed phase. Needs wrk (Debian: apt install wrk) and Python 3 (standard library only).

  python3 scripts/serve_soak.py [--bin target/release/graspmolmo] [--seconds 20] [--json]
"""

import argparse
import asyncio
import base64
import http.client
import json
import os
import re
import resource
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCENE = ROOT / "assets" / "sample-scene"

WRK_LUA = r"""
local body_file = io.open(os.getenv("SOAK_BODY"), "rb")
wrk.method = "POST"
wrk.body = body_file:read("*a")
body_file:close()
wrk.headers["Content-Type"] = "application/json"
local threads = {}
function setup(thread) table.insert(threads, thread) end
function init(args) counts = {} end
function response(status, headers, body)
  counts[status] = (counts[status] or 0) + 1
end
function done(summary, latency, requests)
  local all = {}
  for _, t in ipairs(threads) do
    for s, n in pairs(t:get("counts")) do all[s] = (all[s] or 0) + n end
  end
  local parts = {}
  for s, n in pairs(all) do table.insert(parts, string.format('"%d": %d', s, n)) end
  io.write(string.format('SOAK {"statuses": {%s}, "p50_ms": %.2f, "p99_ms": %.2f, "errors": %d}\n',
    table.concat(parts, ", "), latency:percentile(50) / 1000, latency:percentile(99) / 1000,
    summary.errors.connect + summary.errors.read + summary.errors.write + summary.errors.timeout))
end
"""


def predict_body():
    def b64(name):
        return base64.b64encode((SCENE / name).read_bytes()).decode()

    return json.dumps(
        {
            "rgb": b64("rgb.png"),
            "depth": b64("depth.png"),
            "intrinsics": json.loads((SCENE / "intrinsics.json").read_text()),
            "candidates": b64("grasps.npy"),
            "tasks": ["pour me some tea"],
        }
    ).encode()


class Server:
    def __init__(self, args, workdir):
        self.addr_file = Path(workdir) / "addr"
        cmd = [
            args.bin, "serve", "--port", "0", "--model", args.model, "--no-proposer",
            "--address-file", str(self.addr_file), "--max-queue", str(args.max_queue),
            "--max-connections", str(args.max_connections), "--header-timeout",
            f"{args.header_timeout}s", "--request-timeout", f"{args.request_timeout}s",
        ]
        self.log = open(Path(workdir) / "serve.log", "w")
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT)
        t = time.time()
        while not self.addr_file.exists():
            if self.proc.poll() is not None or time.time() - t > 60:
                raise SystemExit(f"serve did not start: see {self.log.name}")
            time.sleep(0.05)
        host, port = self.addr_file.read_text().rsplit(":", 1)
        self.host, self.port = host, int(port)
        while get(self, "/healthz", timeout=2)[0] != 200:
            if time.time() - t > 120:
                raise SystemExit("serve never got ready")
            time.sleep(0.05)
        self.peak_rss_kib = 0
        self.rss_kib = 0
        self.stop = False
        threading.Thread(target=self._sample_rss, daemon=True).start()

    def _sample_rss(self):
        while not self.stop and self.proc.poll() is None:
            try:
                for line in open(f"/proc/{self.proc.pid}/status"):
                    if line.startswith("VmRSS:"):
                        self.rss_kib = int(line.split()[1])
                        self.peak_rss_kib = max(self.peak_rss_kib, self.rss_kib)
            except OSError:
                return
            time.sleep(0.05)

    @property
    def url(self):
        return f"http://{self.host}:{self.port}"

    def alive(self):
        return self.proc.poll() is None


def get(server, path, timeout=5.0, body=None, headers=None):
    """(status, text, seconds) of one request on a new connection; status 0 when it failed."""
    t = time.time()
    try:
        c = http.client.HTTPConnection(server.host, server.port, timeout=timeout)
        c.request("POST" if body is not None else "GET", path, body=body, headers=headers or {})
        r = c.getresponse()
        text = r.read().decode("utf-8", "replace")
        c.close()
        return r.status, text, time.time() - t
    except (OSError, http.client.HTTPException) as e:
        return 0, str(e), time.time() - t


def metric(server, sample):
    status, text, _ = get(server, "/metrics")
    if status != 200:
        return None
    for line in text.splitlines():
        if line.startswith(sample + " "):
            return float(line.split()[1])
    return 0.0


class Probe:
    """/healthz every 250 ms on a new connection, for the whole run."""

    def __init__(self, server):
        self.server = server
        self.samples = []  # (time, status, seconds)
        self.stop = False
        self.connections_peak = 0.0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        n = 0
        while not self.stop:
            status, _, took = get(self.server, "/healthz", timeout=5)
            self.samples.append((time.time(), status, took))
            n += 1
            if n % 4 == 0:
                v = metric(self.server, "graspmolmo_connections")
                if v is not None:
                    self.connections_peak = max(self.connections_peak, v)
            time.sleep(0.25)

    def window(self, t0, t1):
        return [s for s in self.samples if t0 <= s[0] <= t1]


def longest_outage(samples, answered=("200",)):
    """Seconds of the longest run of probes without an answer in `answered`."""
    worst, start = 0.0, None
    for t, status, took in samples:
        if str(status) not in answered:
            start = t if start is None else start
            worst = max(worst, t + took - start)
        else:
            start = None
    return worst


def wrk(server, path, seconds, connections, body_file=None, threads=2):
    env = dict(os.environ)
    # At a lower priority than the server: the load generator shares its CPUs here, where on a
    # robot it would be another machine.
    cmd = ["nice", "-n", "10", "wrk", "-t", str(threads), "-c", str(connections), "-d", f"{seconds}s", "--latency",
           "--timeout", "30s"]
    if body_file:
        env["SOAK_BODY"] = str(body_file)
        cmd += ["-s", str(body_file.with_suffix(".lua"))]
    out = subprocess.run(cmd + [server.url + path], env=env, capture_output=True, text=True)
    m = re.search(r"^SOAK (.*)$", out.stdout, re.M)
    if m:
        return json.loads(m.group(1))
    # Without the script: wrk's own summary.
    lat = {k: v for k, v in re.findall(r"^\s+(50|99)%\s+(\S+)$", out.stdout, re.M)}
    total = re.search(r"(\d+) requests in", out.stdout)
    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out.stdout)
    n = int(total.group(1)) if total else 0
    bad = int(non2xx.group(1)) if non2xx else 0
    errors = re.search(r"Socket errors: connect (\d+), read (\d+), write (\d+), timeout (\d+)",
                       out.stdout)
    return {
        "statuses": {"200": n - bad, "non-2xx": bad},
        "p50_ms": to_ms(lat.get("50")),
        "p99_ms": to_ms(lat.get("99")),
        "errors": sum(int(x) for x in errors.groups()) if errors else 0,
    }


def to_ms(v):
    if not v:
        return None
    m = re.match(r"([\d.]+)(us|ms|s|m)", v)
    scale = {"us": 1e-3, "ms": 1.0, "s": 1e3, "m": 6e4}[m.group(2)]
    return float(m.group(1)) * scale


def tally(statuses):
    out = {}
    for s in statuses:
        out[str(s)] = out.get(str(s), 0) + 1
    return out


def merge(*ds):
    out = {}
    for d in ds:
        for k, v in d.items():
            out[str(k)] = out.get(str(k), 0) + v
    return out


async def read_status(reader, timeout):
    try:
        line = await asyncio.wait_for(reader.readline(), timeout)
    except (asyncio.TimeoutError, OSError):
        return "open"
    if not line:
        return "closed"
    parts = line.decode("latin-1").split()
    return parts[1] if len(parts) > 1 else "closed"


async def slowloris(server, n, seconds):
    """n connections each sending a head one header a second; how each ended."""

    async def one(i):
        t = time.time()
        try:
            r, w = await asyncio.open_connection(server.host, server.port)
        except OSError:
            return "connect-failed", 0.0
        try:
            w.write(b"GET /healthz HTTP/1.1\r\nHost: soak\r\n")
            await w.drain()
            k = 0
            while time.time() - t < seconds:
                ended = await read_status(r, 1.0)
                if ended != "open":
                    return ended, time.time() - t
                w.write(f"X-Slow-{k}: {i}\r\n".encode())
                await w.drain()
                k += 1
            return "open", time.time() - t
        except OSError:
            return "closed", time.time() - t
        finally:
            w.close()

    return await asyncio.gather(*(one(i) for i in range(n)))


async def slow_bodies(server, n, seconds, size=1 << 20):
    """n predict requests whose bodies come at 100 bytes a second."""

    async def one(i):
        try:
            r, w = await asyncio.open_connection(server.host, server.port)
        except OSError:
            return "connect-failed"
        try:
            w.write(
                f"POST /v1/predict HTTP/1.1\r\nHost: soak\r\nContent-Type: application/json\r\n"
                f"Content-Length: {size}\r\n\r\n".encode()
            )
            t = time.time()
            while time.time() - t < seconds:
                w.write(b" " * 100)
                await w.drain()
                ended = await read_status(r, 1.0)
                if ended != "open":
                    return ended
            return await read_status(r, 5.0)
        except OSError:
            return "closed"
        finally:
            w.close()

    return await asyncio.gather(*(one(i) for i in range(n)))


async def idle_connections(server, n, hold):
    """n connections that send nothing for `hold` seconds; how each ended."""
    conns = []
    for _ in range(n):
        try:
            conns.append(await asyncio.open_connection(server.host, server.port))
        except OSError:
            conns.append(None)
    await asyncio.sleep(hold)
    ends = []
    for c in conns:
        if c is None:
            ends.append("connect-failed")
            continue
        r, w = c
        ends.append(await read_status(r, 0.01) if not r.at_eof() else "closed")
        w.close()
    return ends


def oversized(server, n):
    out = []
    for _ in range(n):
        try:
            s = socket.create_connection((server.host, server.port), timeout=5)
            try:
                s.sendall(b"GET /healthz HTTP/1.1\r\nHost: soak\r\nX-Big: " + b"a" * (100 << 10)
                          + b"\r\n\r\n")
            except OSError:
                pass
            try:
                line = s.makefile("rb").readline().decode("latin-1").split()
                out.append(line[1] if len(line) > 1 else "closed")
            except OSError:
                out.append("reset")
            s.close()
        except OSError:
            out.append("connect-failed")
    return out


def malformed(server, n):
    bodies = [b"{", b"not json", b"[" * 100_000, b'{"a":' * 100_000, b"\xff\xfe\x00",
              json.dumps({"rgb": 1}).encode(), b'{"tasks": [' + b'"x",' * 1000 + b"]"]
    return [get(server, "/v1/predict", timeout=10, body=bodies[i % len(bodies)])[0]
            for i in range(n)]


def drain(server, burst, body):
    """`burst` predicts at once, SIGTERM after the first is admitted; each one's fate."""
    results = [None] * burst

    def one(i):
        status, _, took = get(server, "/v1/predict", timeout=120, body=body,
                              headers={"Content-Type": "application/json"})
        results[i] = status if status else "refused"

    threads = [threading.Thread(target=one, args=(i,)) for i in range(burst)]
    for t in threads:
        t.start()
    time.sleep(0.3)
    server.proc.send_signal(signal.SIGTERM)
    for t in threads:
        t.join()
    code = server.proc.wait(timeout=180)
    return results, code, time.time()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bin", default=str(ROOT / "target" / "release" / "graspmolmo"))
    ap.add_argument("--model", default=str(ROOT / "tests" / "fixtures" / "molmo-tiny-pointer"))
    ap.add_argument("--seconds", type=int, default=20, help="length of the load and slow phases")
    ap.add_argument("--max-queue", type=int, default=8)
    ap.add_argument("--max-connections", type=int, default=256)
    ap.add_argument("--header-timeout", type=float, default=5.0)
    ap.add_argument("--request-timeout", type=float, default=30.0)
    ap.add_argument("--idle", type=int, default=2000, help="idle connections to open")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if not Path(args.bin).is_file():
        raise SystemExit(f"{args.bin}: no such binary (cargo build --release, or --bin PATH)")
    if not shutil.which("wrk"):
        raise SystemExit("wrk not found (Debian: apt install wrk)")
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, max(soft, args.idle + 1024)), hard))

    work = tempfile.mkdtemp(prefix="serve-soak-")
    body_file = Path(work) / "predict.json"
    body = predict_body()
    body_file.write_bytes(body)
    body_file.with_suffix(".lua").write_text(WRK_LUA)
    server = Server(args, work)
    probe = Probe(server)
    phases = []

    def phase(name, run, allowed, note="", needs=None, answered=("200",)):
        t0 = time.time()
        statuses, extra = run()
        t1 = extra.pop("until", time.time())
        samples = probe.window(t0, t1)
        ok_probes = [s for s in samples if str(s[1]) in answered]
        lat = sorted(s[2] * 1e3 for s in ok_probes)
        alive = server.alive() if name != "drain" else extra.get("exit") == 0
        statuses = {k: v for k, v in statuses.items() if v}
        bad = {k: v for k, v in statuses.items() if k not in allowed}
        outage = longest_outage(samples, answered)
        row = {
            "phase": name,
            "seconds": round(t1 - t0, 1),
            "statuses": statuses,
            "unexpected": bad,
            "healthz_probes": len(samples),
            "healthz_failed": len(samples) - len(ok_probes),
            "healthz_longest_outage_s": round(outage, 2),
            "healthz_p50_ms": round(statistics.median(lat), 2) if lat else None,
            "healthz_p99_ms": round(lat[min(len(lat) - 1, int(0.99 * len(lat)))], 2) if lat
            else None,
            "rss_kib": server.rss_kib,
            "alive": alive,
            "note": note,
            **extra,
        }
        row["passed"] = (alive and not bad and outage <= args.header_timeout + 1.0
                         and (needs is None or statuses.get(needs, 0) > 0))
        phases.append(row)
        if not args.json:
            print(f"{name}: {'ok' if row['passed'] else 'FAILED'} {json.dumps(row)}", flush=True)

    s = args.seconds

    def load():
        out = {}
        t = threading.Thread(
            target=lambda: out.update(h=wrk(server, "/healthz", s, 100)), daemon=True)
        t.start()
        p = wrk(server, "/v1/predict", s, 32, body_file)
        t.join()
        return merge(p["statuses"], {f"healthz {k}": v for k, v in out["h"]["statuses"].items()}), {
            "predict_p50_ms": p["p50_ms"], "predict_p99_ms": p["p99_ms"],
            "healthz_wrk_p50_ms": out["h"]["p50_ms"], "healthz_wrk_p99_ms": out["h"]["p99_ms"],
            "socket_errors": p["errors"] + out["h"]["errors"],
        }

    phase("load", load, {"200", "503", "504", "healthz 200"},
          "wrk -c32 predict + wrk -c100 /healthz", needs="200")

    def slow():
        out = {}
        t = threading.Thread(
            target=lambda: out.update(p=wrk(server, "/v1/predict", s, 16, body_file)),
            daemon=True)
        t.start()
        ends = asyncio.run(slowloris(server, 200, s))
        t.join()
        cut = [took for how, took in ends if how in ("closed", "408")]
        return merge(tally(how for how, _ in ends), {f"predict {k}": v
                                                    for k, v in out["p"]["statuses"].items()}), {
            "cut_after_s_max": round(max(cut), 2) if cut else None,
            "predict_p50_ms": out["p"]["p50_ms"], "predict_p99_ms": out["p"]["p99_ms"],
        }

    phase("slowloris", slow, {"closed", "408", "503", "predict 200", "predict 503", "predict 504"},
          "200 heads trickled a header a second, beside wrk -c16 predict", needs="predict 200")

    phase("slow-body", lambda: (tally(asyncio.run(slow_bodies(server, 50, args.request_timeout + 5))), {}),
          {"408", "503"}, "50 predict bodies at 100 bytes a second")

    def idle():
        ends = asyncio.run(idle_connections(server, args.idle, args.header_timeout + 2))
        return tally(ends), {"connections_peak": probe.connections_peak}

    phase("idle", idle, {"closed", "503"}, f"{args.idle} idle connections")
    phase("oversized", lambda: (tally(oversized(server, 100)), {}), {"431"},
          "100 heads of 100 KiB")
    phase("malformed", lambda: (tally(malformed(server, 350)), {}), {"400"},
          "garbage, truncated, 100,000-deep JSON")

    def drained():
        results, code, exited = drain(server, 10 * args.max_queue, body)
        return tally(results), {"exit": code, "until": exited}

    # While draining /healthz answers 503 "draining": an answer, until the server exits.
    phase("drain", drained, {"200", "503"}, f"{10 * args.max_queue} predicts, then SIGTERM",
          needs="200", answered=("200", "503"))
    probe.stop = True
    server.stop = True
    summary = {
        "bin": args.bin,
        "cpu": cpu_model(),
        "peak_rss_kib": server.peak_rss_kib,
        "connections_peak": probe.connections_peak,
        "phases": phases,
        "passed": all(p["passed"] for p in phases),
    }
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(f"\npeak RSS {server.peak_rss_kib / 1024:.1f} MiB, connections held at most "
              f"{probe.connections_peak:.0f}, CPU {summary['cpu']}")
        print("| phase | s | answers by status | /healthz probes failed | longest outage s | "
              "healthz p50/p99 ms | passed |")
        print("|---|---|---|---|---|---|---|")
        for p in phases:
            st = ", ".join(f"{k}: {v}" for k, v in sorted(p["statuses"].items()))
            print(f"| {p['phase']} | {p['seconds']} | {st} | {p['healthz_failed']}/"
                  f"{p['healthz_probes']} | {p['healthz_longest_outage_s']} | "
                  f"{p['healthz_p50_ms']}/{p['healthz_p99_ms']} | {p['passed']} |")
    shutil.rmtree(work, ignore_errors=True)
    return 0 if summary["passed"] else 1


def cpu_model():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


if __name__ == "__main__":
    sys.exit(main())
