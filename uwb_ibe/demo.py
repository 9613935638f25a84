"""``uwb-ibe demo``: a server and a vehicle as two processes on loopback, flying setup A.

``run_demo`` starts ``uwb-ibe offboard serve`` on a free loopback port, a vehicle
(``uwb-ibe onboard fly``) that flies the learning framework against it and a third process that
flies the base case; ``demo_table`` compares the two runs lap by lap.
"""
from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

__all__ = ["DemoError", "run_demo", "demo_table"]


class DemoError(RuntimeError):
    """The server did not start, or a run failed; the message says which."""


def _say(text: str, err: bool = False) -> None:
    print(text, file=sys.stderr if err else sys.stdout, flush=True)


def run_demo(out, iterations: int, seed: int, framework: str, say=_say) -> dict:
    """Fly ``iterations`` laps of setup A (seed ``seed``) with ``framework`` against a server,
    and with ``base`` beside it, each in its own process; returns {"base": metrics document,
    framework: metrics document}, which are also in OUT/base/metrics.json and
    OUT/<framework>/metrics.json (``out`` is made if missing).

    say(text, err): the demo's messages — the server's endpoint and pid, the vehicle's pid (err
    False), and the server's session events as it logs them (err True, from another thread).
    The vehicle's per-lap progress goes to this process's stderr. The server is stopped at the
    end. DemoError if the server does not start or a run fails.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    py = [sys.executable, "-m", "uwb_ibe"]
    server = subprocess.Popen(py + ["offboard", "serve", "--bind", "tcp://127.0.0.1:*"],
                              stderr=subprocess.PIPE, text=True)
    try:
        endpoint = None
        for line in server.stderr:
            if line.startswith("listening on "):
                endpoint = line.split("listening on ", 1)[1].strip()
                break
        if endpoint is None:
            raise DemoError("the server did not start")

        def drain():  # keep the server's stderr pipe flowing, echo its session events
            for text in server.stderr:
                say("server: " + text.rstrip(), True)

        threading.Thread(target=drain, daemon=True).start()
        say(f"server: {endpoint} (pid {server.pid})", False)
        vehicle = subprocess.Popen(py + ["onboard", "fly", "--setup", "A", "--framework", framework,
                                         "--iterations", str(iterations), "--seed", str(seed),
                                         "--server", endpoint, "--out", str(out / framework)])
        say(f"vehicle: {framework} (pid {vehicle.pid}); base case alongside", False)
        base = subprocess.Popen(py + ["onboard", "fly", "--setup", "A", "--framework", "base", "--quiet",
                                      "--iterations", str(iterations), "--seed", str(seed), "--out", str(out / "base")],
                                stdout=subprocess.DEVNULL)
        rc_vehicle, rc_base = vehicle.wait(), base.wait()
        if rc_vehicle or rc_base:
            raise DemoError(f"a run failed (vehicle exit {rc_vehicle}, base exit {rc_base})")
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
    return {fw: json.loads((out / fw / "metrics.json").read_text()) for fw in ("base", framework)}


def demo_table(docs: dict, framework: str, seed: int, iterations: int) -> str:
    """The demo's report of ``run_demo``'s documents (``iterations`` laps each): a blank line,
    then per lap the MAE of ξ (m) and ξ̇ (m/s) of base and ``framework`` and the θ latency, then
    the mean MAE ξ of both over the last half of the laps and how much lower the framework's is."""
    base, ours = docs["base"]["iterations"], docs[framework]["iterations"]
    lines = ["", f"setup A, seed {seed}: MAE ξ (m) and ξ̇ (m/s) per lap",
             f"lap   base ξ  {framework:>4s} ξ   base ξ̇  {framework:>4s} ξ̇   θ latency"]
    for b, m in zip(base, ours):
        lat = f"{m['offboard_latency_s']:.3f} s" if "offboard_latency_s" in m else "-"
        lines.append(f"{b['iteration']:3d}  {b['mae_xi']:7.3f}  {m['mae_xi']:7.3f}  {b['mae_xi_dot']:7.3f}  "
                     f"{m['mae_xi_dot']:7.3f}   {lat}")
    tail = max(1, iterations // 2)
    mb = sum(r["mae_xi"] for r in base[-tail:]) / tail
    mm = sum(r["mae_xi"] for r in ours[-tail:]) / tail
    lines.append(f"\nlast {tail} laps: MAE ξ {mb:.3f} m (base) → {mm:.3f} m ({framework}), "
                 f"{100 * (1 - mm / mb):.0f} % lower")
    return "\n".join(lines)
