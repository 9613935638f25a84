"""Benchmark: the wire. Encoded size of one lap's iteration_log and its round trip on loopback.

Flies one lap of setup A (about 11 s), encodes its log as the vehicle does, and measures the
round trip of that frame to a server that answers immediately (a ROUTER echoing a heartbeat-sized
reply), and of the full iteration_log → bias_update exchange with the mc pipeline. A 15 s lap is
estimated by scaling the size linearly with the lap duration. Not a test: it prints.

    .venv/bin/python benchmarks/wire.py [--repeats 20]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time


from benchmarks.closed_loop import machine
from uwb_ibe.offboard.server import OffboardServer
from uwb_ibe.protocol.codec import decode, encode
from uwb_ibe.protocol.messages import make_message
from uwb_ibe.protocol.transport import ClientTransport, ServerTransport
from uwb_ibe.sim.scenario import load_scenario
from uwb_ibe.flight import fly, hello_body
from uwb_ibe.api import single_threaded_blas


def main(argv=None):
    single_threaded_blas()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args(argv)
    print(f"machine: {machine()}")
    sc = load_scenario("A")
    res = fly(sc, "base", 1, seed=0, keep_logs=True)
    log = res.logs[0]
    duration = res.iterations[0]["duration_s"]
    frame = encode(make_message("iteration_log", "bench", 1, {"iteration": 1, "baro_offset": 0.0, **log}))
    t0 = time.perf_counter()
    for _ in range(args.repeats):
        decode(frame)
    t_decode = (time.perf_counter() - t0) / args.repeats
    print(f"lap of {duration:.2f} s: iteration_log {len(frame) / 1e6:.3f} MB "
          f"({log['imu_time'].size} IMU samples, {log['range'].size} ranges, {log['est_time'].size} estimates, with truth)")
    print(f"15 s lap (scaled): {len(frame) / 1e6 * 15.0 / duration:.3f} MB;  decode {1e3 * t_decode:.1f} ms")

    # raw round trip: the frame to a ROUTER that answers with a small reply at once
    server = ServerTransport("tcp://127.0.0.1:*")
    stop = threading.Event()

    def echo():
        while not stop.is_set():
            got = server.recv(50)
            if got:
                server.send(got[0], b"ok")

    th = threading.Thread(target=echo, daemon=True)
    th.start()
    client = ClientTransport(server.endpoint)
    time.sleep(0.2)
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        assert client.send(frame)
        assert client.recv(5000) == b"ok"
        times.append(time.perf_counter() - t0)
    stop.set()
    th.join()
    client.close()
    server.close()
    print(f"loopback round trip of the log frame: median {1e3 * statistics.median(times):.1f} ms, "
          f"max {1e3 * max(times):.1f} ms ({args.repeats} repeats)")

    # the whole exchange with the mc pipeline (decode, validate, errors, RLS, encode)
    srv = OffboardServer("tcp://127.0.0.1:*")
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, args=(stop,), daemon=True)
    th.start()
    client = ClientTransport(srv.endpoint)
    time.sleep(0.2)
    client.send(encode(make_message("hello", "bench", 0, hello_body(sc, "mc"))))
    client.recv(5000)
    times = []
    for j in range(1, args.repeats + 1):
        msg = encode(make_message("iteration_log", "bench", j, {"iteration": j, "baro_offset": 0.0, **log}))
        t0 = time.perf_counter()
        client.send(msg)
        reply = decode(client.recv(10000))
        times.append(time.perf_counter() - t0)
        assert reply["type"] == "bias_update", reply
    stop.set()
    th.join()
    client.close()
    srv.close()
    print(f"iteration_log → bias_update (mc) round trip: median {1e3 * statistics.median(times):.1f} ms")


if __name__ == "__main__":
    sys.exit(main())
