"""A robot loop with asynchronous execution against `d2vla serve`, with and
without real-time chunking (`--rtc`, SPEC §10), through openpi's own client.

An executor thread plays the current chunk at a fixed control rate while the
main thread asks for the next one: after `--execute` actions of the current
chunk it takes an observation and sends it (with `executed`, the actions
played since the previous observation, and `rtc_delay`, the delay it
expects: the previous call's); the robot keeps moving meanwhile, and when
the reply comes the new chunk takes over at its d-th action, d being the
actions played while the call ran (index 0 of a chunk is the moment its
observation was taken). Without RTC the new chunk knows nothing of what the
robot is doing and the switch jumps; with `--rtc` the server inpaints the
new chunk so that its first actions agree with the ones the robot executes
while it thinks, and the jump is smaller. It prints the largest jump between
consecutive executed actions at a chunk switch (beside it, the largest
step inside a chunk, and how far the new chunk's action at the switch is
from the one the old chunk would have played), in robot units (max over the
action dims).

Each call sends its own flow noise (d2vla's `noise` key): one random vector
for all H actions. A trained policy's chunks are smooth, and a random tiny
model's are too with such noise, while every call still draws another plan
— the case RTC is for: without it every switch jumps to the new plan. With
`--server-noise` the server draws the noise per action, as openpi does;
then a random model's chunks are as rough inside as between chunks, and a
switch cannot be smoother than that roughness.

Run it with the virtual environment tests/serve/run_client_test.sh makes
(`D2VLA_SERVE_VENV`, default /tmp/d2vla-serve-venv):

    cargo build --bin d2vla
    /tmp/d2vla-serve-venv/bin/python examples/rtc_robot_loop.py --spawn target/debug/d2vla

`--spawn BIN` writes a tiny random checkpoint, starts `d2vla serve` on it
twice (plain, then `--rtc`), runs the same loop against each and prints the
two jumps. Against a server you run yourself (LIBERO policy):

    /tmp/d2vla-serve-venv/bin/python examples/rtc_robot_loop.py --port 8000
"""

import argparse
import math
import pathlib
import re
import subprocess
import tempfile
import threading
import time

import numpy as np
from openpi_client import websocket_client_policy

ROOT = pathlib.Path(__file__).resolve().parents[1]


class Executor(threading.Thread):
    """Plays one action every 1/hz s: the current chunk's action at the
    step's index, the last one again when the chunk runs out (starved)."""

    def __init__(self, hz):
        super().__init__(daemon=True)
        self.period = 1.0 / hz
        self.cond = threading.Condition()
        self.chunk = None
        self.index = 0
        self.steps = 0  # actions played so far
        self.played = []  # (action, whether it is the first of a new chunk)
        self.starved = 0
        self.disagree = []  # at each switch: the new chunk's action against the old one's
        self.switched = False
        self.stop = False

    def run(self):
        next_t = time.perf_counter()
        while True:
            with self.cond:
                while self.chunk is None and not self.stop:
                    self.cond.wait()
                    next_t = time.perf_counter()
                if self.stop:
                    return
                if self.index < len(self.chunk):
                    a = self.chunk[self.index]
                else:
                    a = self.chunk[-1]
                    self.starved += 1
                self.played.append((a.copy(), self.switched))
                self.switched = False
                self.index += 1
                self.steps += 1
                self.cond.notify_all()
            next_t += self.period
            time.sleep(max(0.0, next_t - time.perf_counter()))

    def wait_steps(self, since, n):
        """Blocks until n actions were played since step `since`; the step now."""
        with self.cond:
            while self.steps - since < n:
                self.cond.wait()
            return self.steps

    def switch(self, chunk, captured):
        """The new chunk, whose index 0 is step `captured`, takes over now
        (at its d-th action); d."""
        with self.cond:
            d = self.steps - captured
            old = self.chunk
            if old is not None and self.index < len(old) and d < len(chunk):
                # What the old chunk would have played next, against the new one.
                self.disagree.append(float(np.abs(chunk[d] - old[self.index]).max()))
            self.chunk, self.index, self.switched = chunk, d, old is not None
            self.cond.notify_all()
            return d

    def halt(self):
        with self.cond:
            self.stop = True
            self.cond.notify_all()


def observation(state, image, prompt):
    return {
        "observation/image": image,
        "observation/wrist_image": image,
        "observation/state": state,
        "prompt": prompt,
    }


def run_loop(port, hz, calls, execute, seed=0, rtc_delay=True, plan_noise=True):
    """The loop against the server on `port`: the switches' jumps, the steps
    inside chunks, the delays, and how often the robot starved."""
    client = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port)
    meta = client.get_server_metadata()["d2vla"]
    shape = (meta["action_horizon"], 32)
    rng = np.random.default_rng(seed)
    noise_rng = np.random.default_rng(seed + 1)

    def noise():
        if not plan_noise:
            return {}
        return {"noise": np.tile(noise_rng.standard_normal(shape[1]), (shape[0], 1)).astype(np.float32)}

    image = rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)
    prompt = "pick up the black bowl"
    ex = Executor(hz)
    ex.start()
    state = np.zeros(8)
    t0 = time.perf_counter()
    first = client.infer({**observation(state, image, prompt), "reset": True, **noise()})
    latency = time.perf_counter() - t0
    ex.switch(first["actions"], 0)
    captured, delays, guided = 0, [], []
    expect = math.ceil(latency * hz)
    for _ in range(calls):
        now = ex.wait_steps(captured, execute)
        with ex.cond:
            last = ex.played[-1][0]
        state = np.concatenate([last, np.zeros(8 - len(last))])[:8]
        obs = {**observation(state, image, prompt), "executed": now - captured, **noise()}
        if rtc_delay:
            obs["rtc_delay"] = int(min(expect, len(first["actions"])))
        reply = client.infer(obs)
        d = ex.switch(reply["actions"], now)
        captured, expect = now, d
        delays.append(d)
        guided.append(reply["d2vla"].get("rtc"))
    ex.wait_steps(captured, execute)
    ex.halt()
    played = ex.played
    jumps, steps = [], []
    for (a, _), (b, switch) in zip(played, played[1:]):
        (jumps if switch else steps).append(float(np.abs(b - a).max()))
    return {
        "jump_max": max(jumps),
        "jump_mean": float(np.mean(jumps)),
        "step_max": max(steps),
        "step_mean": float(np.mean(steps)),
        "delays": delays,
        "starved": ex.starved,
        "disagree_max": max(ex.disagree, default=float("nan")),
        "disagree_mean": float(np.mean(ex.disagree)) if ex.disagree else float("nan"),
        "rtc": guided[-1],
        "latency_s": latency,
    }


def spawn(binary, ckpt, extra):
    args = [binary, "serve", "--checkpoint", str(ckpt), "--policy", "libero",
            "--tokenizer", str(ROOT / "tests/fixtures/tokenizer/test.model"),
            "--norm-stats", str(ROOT / "tests/fixtures/policy/libero_norm_stats.json"),
            "--port", "0", "--seed", "3", *extra]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    port = int(re.search(r":(\d+)", proc.stdout.readline()).group(1))
    proc.stdout.readline()  # ready
    return proc, port


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--spawn", metavar="BIN", help="start d2vla serve (plain, then --rtc) itself")
    p.add_argument("--hz", type=float, default=0.0,
                   help="control rate [default: picked from the servers' latency so d is about H − execute − 1]")
    p.add_argument("--calls", type=int, default=20)
    p.add_argument("--execute", type=int, default=4, help="actions played before the next observation")
    p.add_argument("--check", action="store_true",
                   help="with --spawn: exit 1 unless the --rtc server's largest switch jump is the smaller")
    p.add_argument("--server-noise", action="store_true",
                   help="let the server draw each call's noise (per action) instead of one vector for all H actions")
    a = p.parse_args()
    if not a.spawn:
        hz = a.hz or 10.0
        r = run_loop(a.port, hz, a.calls, a.execute, plan_noise=not a.server_noise)
        print(f"{hz:.1f} Hz: largest jump at a chunk switch {r['jump_max']:.4f} (mean {r['jump_mean']:.4f}); "
              f"largest step inside a chunk {r['step_max']:.4f}; delays {r['delays']}; starved {r['starved']}")
        return
    with tempfile.TemporaryDirectory() as d:
        ckpt = pathlib.Path(d) / "tiny.safetensors"
        subprocess.run([a.spawn, "init", "--preset", "tiny", "--out", str(ckpt)], check=True,
                       capture_output=True)
        servers = {"plain": spawn(a.spawn, ckpt, []), "rtc": spawn(a.spawn, ckpt, ["--rtc"])}
        try:
            hz = a.hz
            if not hz:
                # The slower server's latency (the guided one), after a warm-up.
                lat = []
                for _, port in servers.values():
                    c = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port)
                    obs = observation(np.zeros(8), np.zeros((224, 224, 3), np.uint8), "warm")
                    # Two calls compile what the first guided call needs; then five timed.
                    for _ in range(3):
                        c.infer({**obs, "executed": a.execute})
                    times = []
                    for _ in range(5):
                        t = time.perf_counter()
                        c.infer({**obs, "executed": a.execute})
                        times.append(time.perf_counter() - t)
                    lat.append(float(np.median(times)))
                horizon = c.get_server_metadata()["d2vla"]["action_horizon"]
                hz = (horizon - a.execute - 1) / max(lat)
                print(f"median latency: plain {lat[0] * 1e3:.0f} ms, rtc {lat[1] * 1e3:.0f} ms: {hz:.1f} Hz", flush=True)
            results = {}
            for name, (_, port) in servers.items():
                results[name] = r = run_loop(port, hz, a.calls, a.execute, plan_noise=not a.server_noise)
                print(f"{name:>5} at {hz:.1f} Hz, execute {a.execute}, {a.calls} switches: largest jump at a chunk "
                      f"switch {r['jump_max']:.4f} (mean {r['jump_mean']:.4f}); largest step inside a chunk "
                      f"{r['step_max']:.4f} (mean {r['step_mean']:.4f}); new vs old chunk at the switch {r['disagree_max']:.4f} "
                      f"(mean {r['disagree_mean']:.4f}); delays {r['delays']}; "
                      f"starved {r['starved']}; last reply's rtc {r['rtc']}", flush=True)
            ratio = results["rtc"]["jump_max"] / results["plain"]["jump_max"]
            print(f"largest switch jump: plain {results['plain']['jump_max']:.4f}, rtc {results['rtc']['jump_max']:.4f} "
                  f"(rtc/plain {ratio:.2f}); mean: plain {results['plain']['jump_mean']:.4f}, "
                  f"rtc {results['rtc']['jump_mean']:.4f}; the new chunk against the old one at the switch (mean): "
                  f"plain {results['plain']['disagree_mean']:.4f}, rtc {results['rtc']['disagree_mean']:.4f}")
            if a.check and not ratio < 1.0:
                raise SystemExit(f"the --rtc server's largest switch jump is not the smaller (rtc/plain {ratio:.2f})")
        finally:
            for proc, _ in servers.values():
                proc.terminate()
                proc.wait(timeout=30)


if __name__ == "__main__":
    main()
