"""Property-based fuzzing at volume against one `uwb-ibe offboard serve` process while a vehicle
flies RIBE laps against it (the hardening acceptance): ``--messages`` Hypothesis-generated
messages of every type (tests/fuzzing.py: valid envelopes with mutated bodies, boundary values,
type confusion) and, after every ``--hostile-every`` of them, one of the decoder-exhausting frames
of ``tests.fuzzing.hostile_frames`` (deep nesting, empty-array and empty-map floods), each of
which must get exactly one reply of the protocol within 10 s; a
heartbeat every 20 ms from another process throughout (so the fuzzer's and the vehicle's Python
work in this process cannot delay it), its latency percentiles printed with the messages being
fuzzed at the slowest heartbeats; the
server's RSS at start, at the end and its peak; and the vehicle's metrics against the same flight
with no fuzzing (equal apart from the link's latencies).

    .venv/bin/python -m benchmarks.fuzz_server [--messages 100000] [--laps 4] [--workers 1]

Not a test: it prints (100,000 messages take ~10–15 minutes on 2 cores).
"""
from __future__ import annotations

import argparse
import bisect
import multiprocessing
import platform
import threading
import time

import numpy as np
from uwb_ibe.api import single_threaded_blas


def _watch(endpoint, stop, out):
    """In a process of its own: heartbeats until ``stop`` is set, then (latencies s, sent_at s, lost)."""
    from tests.fuzzing import Heartbeats

    watch = Heartbeats(endpoint, stop)
    watch.run()
    out.send((watch.latencies, watch.sent_at, watch.lost))


def main(argv=None) -> int:
    single_threaded_blas()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--messages", type=int, default=100_000)
    ap.add_argument("--laps", type=int, default=4)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--framework", default="ribe")
    ap.add_argument("--hostile-every", type=int, default=100, help="a hostile frame after every N messages (0: none)")
    args = ap.parse_args(argv)

    from hypothesis import HealthCheck, given, settings

    from uwb_ibe.onboard.link import LinkClient
    from uwb_ibe.protocol.codec import decode
    from uwb_ibe.protocol.messages import ERROR_CODES, validate
    from uwb_ibe.sim.scenario import load_scenario
    from tests.fuzzing import dealer, frame, hostile_frames, mutated_messages
    from tests.test_fuzz_properties import _strip
    from tests.util import rss_kb, start_server
    from uwb_ibe.flight import fly, hello_body

    server = start_server("--bind", "tcp://127.0.0.1:*", "--quiet", "--workers", str(args.workers),
                          "--max-sessions", "100000")
    sc = load_scenario("A")
    counts = {"sent": 0, "errors": 0, "unanswered": 0, "invalid": 0, "hostile": 0}
    hostile = hostile_frames()
    try:
        t0 = time.perf_counter()
        quiet = fly(sc, args.framework, args.laps, seed=7,
                    link=LinkClient(server.endpoint, "quiet", hello_body(sc, args.framework), timeout_s=120))
        quiet_s = time.perf_counter() - t0
        rss_start = rss_kb(server.pid)
        mp = multiprocessing.get_context("spawn")
        stop, (got, out) = mp.Event(), mp.Pipe(duplex=False)
        watcher = mp.Process(target=_watch, args=(server.endpoint, stop, out), daemon=True)
        watcher.start()
        flown = {}
        fuzzed = []  # (time.time() when sent, type, encoded bytes) of every fuzz message

        def vehicle():
            # fly for as long as the fuzzing lasts: the same flight again and again
            while not stop.is_set():
                flown["res"] = fly(sc, args.framework, args.laps, seed=7, link=LinkClient(
                    server.endpoint, f"fuzzed-{len(flown)}", hello_body(sc, args.framework), timeout_s=120))
                flown["n"] = flown.get("n", 0) + 1
                if _strip(flown["res"].iterations) != _strip(quiet.iterations):
                    flown["differs"] = True

        flyer = threading.Thread(target=vehicle, daemon=True)
        flyer.start()
        sock = dealer(server.endpoint)
        t_fuzz, t_fuzz_wall = time.perf_counter(), time.time()

        @settings(max_examples=args.messages, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        @given(mutated_messages())
        def one(msg):
            data = frame(msg)
            kind = str(msg.get("type", "?")) if isinstance(msg, dict) else "?"
            if args.hostile_every and counts["sent"] % args.hostile_every == args.hostile_every - 1:
                kind, data = hostile[counts["hostile"] % len(hostile)]
                counts["hostile"] += 1
            fuzzed.append((time.time(), kind, len(data)))
            sock.send(data)
            counts["sent"] += 1
            if counts["sent"] % 10_000 == 0:
                print(f"  {counts['sent']} messages, {time.perf_counter() - t_fuzz:.0f} s", flush=True)
            if not sock.poll(10_000):
                counts["unanswered"] += 1
                return
            try:
                reply = validate(decode(sock.recv()))
                if reply["type"] == "error":
                    counts["errors"] += 1
                    assert reply["body"]["code"] in ERROR_CODES
            except Exception:  # noqa: BLE001 - counted: a reply the protocol does not allow
                counts["invalid"] += 1

        one()
        fuzz_s = time.perf_counter() - t_fuzz
        stop.set()
        latencies, sent_at, lost = got.recv()
        watcher.join(10)
        flyer.join(600)
        alive = server.poll() is None
        peak_kb, rss_end = rss_kb(server.pid, "VmHWM"), rss_kb(server.pid)
    finally:
        server.terminate()
        server.wait(timeout=30)
    lat = 1000 * np.array(latencies)
    print(f"machine: {platform.processor() or platform.machine()}, Python {platform.python_version()}, "
          f"server workers {args.workers}")
    print(f"{counts['sent']} messages ({counts['hostile']} of them hostile frames) in {fuzz_s:.0f} s "
          f"({counts['sent'] / fuzz_s:.0f}/s): {counts['errors']} error "
          f"replies, {counts['sent'] - counts['errors'] - counts['unanswered'] - counts['invalid']} other replies, "
          f"{counts['unanswered']} unanswered within 10 s, {counts['invalid']} replies outside the protocol")
    print(f"heartbeats: {lat.size} answered, {lost} lost; latency p50 {np.percentile(lat, 50):.1f} ms, "
          f"p99 {np.percentile(lat, 99):.1f} ms, max {lat.max():.1f} ms; {int((lat > 100).sum())} over 100 ms")
    times = [f[0] for f in fuzzed]
    for i in np.argsort(lat)[::-1][:3]:
        # the fuzz message being answered when the heartbeat was sent (the last one sent before it)
        k = bisect.bisect(times, sent_at[i]) - 1
        what = f"{fuzzed[k][1]} of {fuzzed[k][2]} bytes sent {1000 * (sent_at[i] - fuzzed[k][0]):.0f} ms before" \
            if k >= 0 else "no fuzz message yet"
        print(f"  slow heartbeat: {lat[i]:.1f} ms, {sent_at[i] - t_fuzz_wall:.1f} s into the fuzzing; in flight: {what}")
    print(f"vehicle: {flown.get('n', 0)} flights of {args.laps} {args.framework} laps during the fuzzing "
          f"(one alone took {quiet_s:.0f} s); metrics {'DIFFER from' if flown.get('differs') else 'equal to'} the "
          "flight without fuzzing")
    print(f"server: {'alive' if alive else 'DIED'}; RSS {rss_start / 1024:.0f} MB after the quiet flight, "
          f"{rss_end / 1024:.0f} MB at the end, peak {peak_kb / 1024:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
