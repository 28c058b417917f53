#!/usr/bin/env python3
"""Overload and soak runs of `air2 serve`, driven by `air2 loadtest`.

Starts the release binary on loopback ports, then:

1. capacity: closed loop at --capacity-concurrency (2) for --capacity-seconds;
   capacity C = successful requests per second;
2. unloaded latency: open loop at 10% of C;
3. overload: open loop at --overload-factor x C for --overload-seconds, with
   the load tester's recovery probe: the server must keep running, shed with
   RESOURCE_EXHAUSTED only, keep the p99 of the requests it accepts within
   2x the unloaded p99, and answer again within 1 s of the load ending;
4. soak: capacity is measured again (the same closed loop) and the soak runs
   open loop at --soak-fraction x the lower of the two measurements for
   --soak-seconds, the server's resident memory read from /proc every 5 s:
   no error responses, and the RSS at the end within 5% of the RSS after
   --warmup-seconds. (On these shared VMs one 20 s window measured anything
   from 128 to 163 req/s; 70% of a lucky window is 90% of an ordinary one.)

The overload and soak reports carry the load tester's per-second timeline,
and every second the script also records the machine's CPU use from
/proc/stat (busy, and *steal*: time the hypervisor gave our vCPUs to
someone else) and the server's own CPU time, so that a second in which the
server shed can be lined up with what the machine was doing then (the
summary lists them).

Writes every load-test report and the RSS series to --out (JSON) and prints a
summary table; exits non-zero when a goal is missed. Needs
`cargo build --release` first. Standard library only.

    python3 scripts/reliability.py                        # the full run, ~14 min
    python3 scripts/reliability.py --soak-seconds 60      # a quick look

The load tester shares the machine with the server, so on a 2-core machine
the client's own CPU use is part of what the server competes with.

Dips in capacity on demand: --dip-every S starts --dip-threads busy-loop
processes every S seconds of the soak, for --dip-seconds each, which take
the server's CPU the way a noisy neighbour or the hypervisor does (their
CPU shows as "other"). The summary lists each dip's errors and slowest
answer, so a shedding rule can be tried against dips of a known size
instead of waiting for the machine to have them:

    python3 scripts/reliability.py --skip-overload --soak-seconds 300 \
        --dip-every 20 --dip-seconds 2 --dip-threads 2 --out out/reliability/dips

(docs/reliability.md "Dips in capacity" runs: two busy loops took 85-90% of a
core; one takes about half as much)
"""

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BIN = ROOT / "target" / "release" / "air2"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS")


def cpu_ticks():
    """(busy, steal, total) jiffies of the whole machine, from /proc/stat.
    busy is what ran here (user, nice, system, irq, softirq); steal is time
    the hypervisor ran something else on our vCPUs."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    idle, steal = v[3] + v[4], v[7]  # idle + iowait; steal
    total = sum(v[:8])  # guest time is already inside user
    return total - idle - steal, steal, total


def proc_ticks(pid):
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


# Busy-loop processes of an injected dip: children of this script that are
# not the load tester.
HOG_PIDS = set()


def tester_ticks(server_pid):
    """CPU of this script's other children: the load tester."""
    me = os.getpid()
    pids = set()
    for tid in os.listdir(f"/proc/{me}/task"):
        try:
            with open(f"/proc/{me}/task/{tid}/children") as f:
                pids.update(int(p) for p in f.read().split())
        except OSError:
            pass
    total = 0
    for pid in pids - {server_pid} - HOG_PIDS:
        try:
            total += proc_ticks(pid)
        except OSError:  # it just exited
            pass
    return total


class CpuSampler:
    """Per-second CPU use while a load runs: a list of {unix_s, busy_pct,
    steal_pct, server_pct, tester_pct, other_pct}, the second that began at
    unix_s, in percent of one core summed over cores (2 cores busy = 200).
    other = busy - server - tester: anything else on the machine."""

    def __init__(self, pid):
        self.pid, self.samples, self.done = pid, [], threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self):
        hz = os.sysconf("SC_CLK_TCK")
        start = time.monotonic()
        last = (cpu_ticks(), proc_ticks(self.pid), None, start)
        while not self.done.wait(1.0 - (time.monotonic() - start) % 1.0):
            now = time.monotonic()
            machine, server, tester = cpu_ticks(), proc_ticks(self.pid), tester_ticks(self.pid)
            (m0, s0, l0, t0) = last
            span = (now - t0) * hz
            pct = lambda ticks: round(100 * ticks / span, 1)  # noqa: E731
            if l0 is not None and tester >= l0:  # the tester's first second, or it restarted: no figure
                busy, server_pct, tester_pct = pct(machine[0] - m0[0]), pct(server - s0), pct(tester - l0)
                self.samples.append(
                    {
                        "unix_s": round(time.time() - (now - t0), 3),
                        "busy_pct": busy,
                        "steal_pct": pct(machine[1] - m0[1]),
                        "server_pct": server_pct,
                        "tester_pct": tester_pct,
                        "other_pct": round(max(0.0, busy - server_pct - tester_pct), 1),
                    }
                )
            last = (machine, server, tester, now)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.done.set()
        self.thread.join()


def median(xs):
    """statistics.median, but NaN for no samples (a phase too short to sample)."""
    return statistics.median(xs) if xs else float("nan")


CPU_KEYS = ("busy_pct", "steal_pct", "server_pct", "tester_pct", "other_pct")


def cpu_second(report, cpu, t):
    """The CPU sample that overlaps second t of the load test the most
    ({} when there is none)."""
    mid = report["started_unix_s"] + t + 0.5
    return min(cpu, key=lambda c: abs(c["unix_s"] + 0.5 - mid), default={})


def shed_seconds(report, cpu):
    """The seconds of a run in which requests failed, with the run's own
    figures and the machine's CPU use in that second, next to the run's
    medians: what a reader needs to tell a slower machine from a rule that
    fired too early."""
    timeline = report.get("timeline") or []
    rows = []
    for s in timeline:
        errors = sum(s["errors_by_code"].values())
        if errors:
            c = cpu_second(report, cpu, s["t_s"])
            rows.append({**s, "errors": errors, **{k: c.get(k) for k in CPU_KEYS}})
    medians = {
        "ok_per_s": median([s["ok"] for s in timeline]),
        "p99_ms": median([s["p99_ms"] for s in timeline if s["p99_ms"] is not None]),
        **{k: median([c[k] for c in cpu]) for k in CPU_KEYS},
    }
    return rows, medians


STEAL_HIGH = 20.0  # percent of one core: a fifth of a core gone


def steal_attribution(report, cpu):
    """How the run's errors split between seconds in which the hypervisor
    took at least STEAL_HIGH% of a core and the others. Information, not a
    goal: a server cannot serve with CPU it is not given."""
    high = low = errors_high = errors_low = 0
    for s in report.get("timeline") or []:
        errors = sum(s["errors_by_code"].values())
        if cpu_second(report, cpu, s["t_s"]).get("steal_pct", 0.0) >= STEAL_HIGH:
            high, errors_high = high + 1, errors_high + errors
        else:
            low, errors_low = low + 1, errors_low + errors
    return {
        "steal_threshold_pct": STEAL_HIGH,
        "seconds_with_steal": high,
        "errors_in_them": errors_high,
        "seconds_without": low,
        "errors_in_those": errors_low,
    }


def print_shed_seconds(name, rows, medians):
    print(f"{name}: errors in {len(rows)} seconds; medians over the run: {json.dumps(medians)}")
    for r in rows[:40]:
        print(
            f"  t={r['t_s']:>4} s  ok {r['ok']:>4}  errors {r['errors']:>4}  p99 {r['p99_ms'] or float('nan'):6.1f} ms  "
            f"machine busy {r['busy_pct']}%  steal {r['steal_pct']}%  server {r['server_pct']}%  "
            f"tester {r['tester_pct']}%  other {r['other_pct']}%"
        )
    if len(rows) > 40:
        print(f"  ... {len(rows) - 40} more in the report")


class Dips:
    """Every `every` seconds (from `every` on) starts `threads` busy loops
    for `seconds`; records when each dip began and ended (unix seconds)."""

    def __init__(self, every, seconds, threads):
        self.every, self.seconds, self.threads = every, seconds, threads
        self.spans, self.done = [], threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self):
        while not self.done.wait(self.every):
            hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(self.threads)]
            HOG_PIDS.update(h.pid for h in hogs)
            start = time.time()
            self.done.wait(self.seconds)
            for h in hogs:
                h.kill()
                h.wait()
            self.spans.append({"start_unix_s": start, "end_unix_s": time.time()})
            HOG_PIDS.difference_update(h.pid for h in hogs)

    def __enter__(self):
        if self.every > 0:
            self.thread.start()
        return self

    def __exit__(self, *exc):
        self.done.set()
        if self.thread.is_alive():
            self.thread.join()


def dip_summary(report, cpu, spans):
    """Per dip: the load test's seconds it touched (and the one after, as
    the queue drains), their errors and slowest answer, and the CPU the
    busy loops (other) and the server had in the dip's seconds."""
    t0 = report["started_unix_s"]
    timeline = {s["t_s"]: s for s in report.get("timeline") or []}
    rows = []
    for d in spans:
        first, last = int(d["start_unix_s"] - t0), int(d["end_unix_s"] - t0) + 1
        secs = [timeline[t] for t in range(first, last + 1) if t in timeline]
        inside = [cpu_second(report, cpu, t) for t in range(first, last)]
        rows.append({
            **d,
            "t_s": first,
            "errors": sum(sum(s["errors_by_code"].values()) for s in secs),
            "max_ms": max((s["max_ms"] for s in secs if s["max_ms"] is not None), default=None),
            "other_pct": median([c["other_pct"] for c in inside if c]),
            "server_pct": median([c["server_pct"] for c in inside if c]),
        })
    return rows


def loadtest(addr, scenarios, *args):
    cmd = [str(BIN), "loadtest", "--addr", addr, "--scenarios", str(scenarios), "--json", *map(str, args)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", default=ROOT / "tests" / "fixtures" / "intersections.tfrecord")
    ap.add_argument("--out", default=ROOT / "out" / "reliability")
    ap.add_argument("--capacity-concurrency", type=int, default=2, help="closed-loop clients; 2 = the default pipeline concurrency, so none is shed")
    ap.add_argument("--capacity-seconds", type=float, default=20)
    ap.add_argument("--unloaded-seconds", type=float, default=20)
    ap.add_argument("--overload-factor", type=float, default=4.0)
    ap.add_argument("--overload-seconds", type=float, default=60)
    ap.add_argument("--soak-fraction", type=float, default=0.7)
    ap.add_argument("--soak-seconds", type=float, default=600)
    ap.add_argument("--warmup-seconds", type=float, default=60, help="soak: RSS reference taken this long in")
    ap.add_argument("--skip-soak", action="store_true")
    ap.add_argument("--skip-overload", action="store_true", help="only capacity and the soak (with --dip-every: try a shedding rule)")
    ap.add_argument("--dip-every", type=float, default=0, help="soak: start an injected dip in capacity every this many seconds (0 = none)")
    ap.add_argument("--dip-seconds", type=float, default=2, help="how long each dip lasts")
    ap.add_argument("--dip-threads", type=int, default=1, help="busy-loop processes per dip")
    ap.add_argument(
        "--env", action="append", default=[], metavar="KEY=VALUE", help="server config override, e.g. AIR2__SERVER__MAX_QUEUE_WAIT_MS=10"
    )
    args = ap.parse_args()
    if not BIN.exists():
        sys.exit(f"{BIN} not found: run `cargo build --release` first")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    addr = f"127.0.0.1:{free_port()}"
    env = dict(os.environ)
    for kv in args.env:
        k, _, v = kv.partition("=")
        env[k] = v
    server = subprocess.Popen(
        [str(BIN), "serve", "--addr", addr, "--metrics-addr", f"127.0.0.1:{free_port()}"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=open(out / "server.log", "w"),
    )
    results = {"server_env": args.env, "scenarios": str(args.scenarios)}
    goals = {}
    try:
        t0 = time.time()
        while subprocess.run([str(BIN), "health", "--addr", addr, "--timeout", "2"], capture_output=True).returncode != 0:
            if server.poll() is not None or time.time() - t0 > 120:
                sys.exit("the server did not become SERVING (see server.log)")
            time.sleep(0.2)
        lt = lambda *a: loadtest(addr, args.scenarios, *a)  # noqa: E731
        lt("--concurrency", 2, "--duration", 3)  # warm-up

        def sampled(name, *a):
            """A load test with the CPU sampled; its steal, summarized."""
            with CpuSampler(server.pid) as cpu:
                report = lt(*a)
            results[name], results[name + "_cpu"] = report, cpu.samples
            st = [c["steal_pct"] for c in cpu.samples] or [0.0]
            return report, f"(CPU steal: median {median(st):.0f}%, max {max(st):.0f}%)"

        cap, steal = sampled("capacity", "--concurrency", args.capacity_concurrency, "--duration", args.capacity_seconds)
        capacity = cap["throughput_rps"]
        print(f"capacity: {capacity:.1f} req/s at concurrency {args.capacity_concurrency} {steal}", flush=True)

        if not args.skip_overload:
            unloaded, steal = sampled("unloaded", "--rate", round(0.1 * capacity, 2), "--duration", args.unloaded_seconds)
            p99_unloaded = unloaded["latency_ms"]["p99"]
            print(f"unloaded ({0.1 * capacity:.1f} req/s): p99 {p99_unloaded:.1f} ms {steal}", flush=True)

            rate = round(args.overload_factor * capacity, 1)
            over, steal = sampled("overload", "--rate", rate, "--duration", args.overload_seconds, "--recovery-probe", "--timeline")
            codes = over["errors_by_code"]
            shed = codes.get("RESOURCE_EXHAUSTED", 0)
            other = {k: v for k, v in codes.items() if k != "RESOURCE_EXHAUSTED"}
            p99_over = over["latency_ms"]["p99"] if over["latency_ms"] else float("inf")
            alive = server.poll() is None
            goals["overload: server keeps running"] = alive
            goals["overload: sheds with RESOURCE_EXHAUSTED, no other error"] = shed > 0 and not other
            goals["overload: accepted p99 <= 2x unloaded p99"] = p99_over <= 2 * p99_unloaded
            goals["overload: recovers within 1 s"] = over["recovery_ms"] is not None and over["recovery_ms"] <= 1000
            print(
                f"overload ({rate} req/s for {args.overload_seconds:.0f} s): {over['ok']} ok ({over['throughput_rps']:.1f}/s), "
                f"{shed} shed, other errors {other}, accepted p99 {p99_over:.1f} ms "
                f"({p99_over / p99_unloaded:.2f}x unloaded), recovery {over['recovery_ms']} ms {steal}",
                flush=True,
            )

        if not args.skip_soak:
            cap2, steal = sampled("capacity_before_soak", "--concurrency", args.capacity_concurrency, "--duration", args.capacity_seconds)
            soak_capacity = min(capacity, cap2["throughput_rps"])
            print(f"capacity before the soak: {cap2['throughput_rps']:.1f} req/s {steal}; the soak uses {soak_capacity:.1f}", flush=True)
            soak_rate = round(args.soak_fraction * soak_capacity, 1)
            samples = []
            done = threading.Event()

            def sample():
                start = time.time()
                while not done.is_set():
                    samples.append((round(time.time() - start, 1), round(rss_mb(server.pid), 1)))
                    done.wait(5)

            sampler = threading.Thread(target=sample)
            sampler.start()
            with CpuSampler(server.pid) as cpu, Dips(args.dip_every, args.dip_seconds, args.dip_threads) as dips:
                soak = lt("--rate", soak_rate, "--duration", args.soak_seconds, "--timeline")
            done.set()
            sampler.join()
            samples.append((round(args.soak_seconds, 1), round(rss_mb(server.pid), 1)))
            results["soak"] = soak
            results["soak_rss_mb"] = samples
            results["soak_cpu"] = cpu.samples
            rows, medians = shed_seconds(soak, cpu.samples)
            results["soak_error_seconds"] = {"seconds": rows, "medians": medians}
            warm = next((r for t, r in samples if t >= args.warmup_seconds), samples[0][1])
            end = samples[-1][1]
            growth = (end - warm) / warm
            goals["soak: no error responses"] = soak["errors"] == 0
            goals["soak: RSS at the end within 5% of after warm-up"] = abs(growth) <= 0.05
            print(
                f"soak ({soak_rate} req/s for {args.soak_seconds:.0f} s): {soak['ok']} ok, {soak['errors']} errors, "
                f"p50 {soak['latency_ms']['p50']:.1f} ms p99 {soak['latency_ms']['p99']:.1f} ms; "
                f"RSS {warm:.1f} MiB at {args.warmup_seconds:.0f} s, {end:.1f} MiB at the end ({100 * growth:+.2f}%), "
                f"max {max(r for _, r in samples):.1f} MiB",
                flush=True,
            )
            print_shed_seconds("soak", rows, medians)
            results["soak_steal"] = a = steal_attribution(soak, cpu.samples)
            print(
                f"soak: {a['seconds_with_steal']} seconds with CPU steal >= {STEAL_HIGH:.0f}% had {a['errors_in_them']} errors; "
                f"the other {a['seconds_without']} seconds had {a['errors_in_those']}",
                flush=True,
            )
            if args.dip_every > 0:
                results["soak_dips"] = rows = dip_summary(soak, cpu.samples, dips.spans)
                print(
                    f"soak: {len(rows)} injected dips of {args.dip_seconds:g} s ({args.dip_threads} busy loop(s)), "
                    f"{sum(r['errors'] for r in rows)} errors in them; busy loops' CPU median "
                    f"{median([r['other_pct'] for r in rows]):.0f}%, the server's {median([r['server_pct'] for r in rows]):.0f}%",
                    flush=True,
                )
                for r in rows:
                    print(f"  dip at t={r['t_s']:>4} s: errors {r['errors']:>3}  slowest {r['max_ms']} ms  "
                          f"busy loops {r['other_pct']}%  server {r['server_pct']}%")
        goals["server still running at the end"] = server.poll() is None
    finally:
        if server.poll() is None:
            server.send_signal(signal.SIGTERM)
            try:
                results["exit_code"] = server.wait(timeout=30)
            except subprocess.TimeoutExpired:
                server.kill()
                results["exit_code"] = None
    results["goals"] = goals
    (out / "reliability.json").write_text(json.dumps(results, indent=2))
    print()
    for name, ok in goals.items():
        print(f"{'PASS' if ok else 'FAIL'} {name}")
    print(f"reports: {out / 'reliability.json'}")
    sys.exit(0 if all(goals.values()) else 1)


if __name__ == "__main__":
    main()
