"""openpi's own client (PyPI `openpi-client`) against `d2vla serve`.

For the LIBERO and DROID presets: a server on a tiny random checkpoint is
started on a free loopback port, `WebsocketClientPolicy` connects unchanged,
the metadata arrives, LIBERO- and DROID-shaped observations (as openpi's
example clients build them) come back as `actions` of the preset's shape, and
the actions equal what the library returns for the same messages stepped
alone (`d2vla serve --offline`, the same inputs and noise). Then a bad
observation: the client raises with the server's message, and a new client
is served.

Run by tests/serve/run_client_test.sh (D2VLA_BIN: the d2vla binary).
"""

import json
import os
import pathlib
import re
import subprocess
import sys
import tempfile
import time

import numpy as np
from openpi_client import msgpack_numpy
from openpi_client import websocket_client_policy

ROOT = pathlib.Path(__file__).resolve().parents[2]
BIN = os.environ.get("D2VLA_BIN", str(ROOT / "target" / "debug" / "d2vla"))
BACKEND = os.environ.get("D2VLA_TEST_BACKENDS", "vulkan").split(",")[0].strip()
TOKENIZER = ROOT / "tests" / "fixtures" / "tokenizer" / "test.model"
H, D = 8, 32  # the tiny preset's horizon and model action dim

passed = 0
failed = 0


def check(cond, what):
    global passed, failed
    if cond:
        passed += 1
    else:
        failed += 1
        print(f"FAIL: {what}", flush=True)


def serve_args(ckpt, policy):
    args = [
        "--checkpoint", str(ckpt),
        "--norm-stats", str(ROOT / "tests" / "fixtures" / "policy" / f"{policy}_norm_stats.json"),
        "--policy", policy,
        "--backend", BACKEND,
        "--tokenizer", str(TOKENIZER),
    ]
    return args


def start(ckpt, policy):
    proc = subprocess.Popen(
        [BIN, "serve", *serve_args(ckpt, policy), "--port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    deadline = time.time() + 120
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"d2vla serve exited ({proc.wait()})")
        m = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
        if m:
            print(line.strip(), flush=True)
            return proc, int(m.group(1))
    proc.kill()
    raise RuntimeError("d2vla serve did not start in 120 s")


def libero_obs(rng, prompt):
    # examples/libero/main.py: 224×224 uint8 frames (rotated, resized by the
    # client), the float64 state (eef pos, axis-angle, gripper qpos).
    return {
        "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/state": rng.uniform(-1, 1, 8),
        "prompt": prompt,
    }


def droid_obs(rng, prompt):
    # examples/droid/main.py: frames resized to 224×224 by the client; here
    # the cameras' own 180×320 too, which the server resizes.
    side = (180, 320, 3) if rng.uniform() < 0.5 else (224, 224, 3)
    return {
        "observation/exterior_image_1_left": rng.integers(0, 256, side, dtype=np.uint8),
        "observation/wrist_image_left": rng.integers(0, 256, side, dtype=np.uint8),
        "observation/joint_position": rng.uniform(-1, 1, 7),
        "observation/gripper_position": rng.uniform(0, 1, 1),
        "prompt": prompt,
    }


def run_preset(tmp, ckpt, policy, make, dims):
    rng = np.random.default_rng(7)
    observations = []
    for i in range(7):
        obs = make(rng, "pick up the black bowl" if i < 4 else "put it on the plate")
        if i in (1, 5):
            # d2vla extension: the flow's X₀ for this call (as openpi's Policy.infer(obs, noise=...)).
            obs["noise"] = rng.standard_normal((H, D)).astype(np.float32)
        if i == 3:
            # d2vla extension: start a new episode on this connection.
            obs["reset"] = True
        observations.append(obs)

    proc, port = start(ckpt, policy)
    try:
        client = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port)
        check(client.get_server_metadata() == {}, f"{policy}: metadata is {{}}")
        replies = [client.infer(o) for o in observations]
        for i, r in enumerate(replies):
            a = r["actions"]
            check(isinstance(a, np.ndarray) and a.dtype == np.float32 and a.shape == (H, dims),
                  f"{policy}: call {i} actions {getattr(a, 'dtype', None)} {getattr(a, 'shape', None)}, want float32 ({H}, {dims})")
            check("infer_ms" in r["policy_timing"] and "infer_ms" in r["server_timing"],
                  f"{policy}: call {i} timings")
            check(("prev_total_ms" in r["server_timing"]) == (i > 0),
                  f"{policy}: call {i} prev_total_ms from the second reply on")
        kinds = [r["d2vla"]["kind"] for r in replies]
        news = [r["d2vla"]["new_episode"] for r in replies]
        check(news == [True, False, False, True, True, False, False],
              f"{policy}: new episodes on connect, reset and a new prompt: {news}")
        print(f"{policy}: kinds {kinds}, t {[r['d2vla']['t'] for r in replies]}", flush=True)

        # A bad observation: openpi's client raises with the server's text.
        bad = dict(observations[0])
        del bad["prompt"]
        bad_state = "observation/state" if policy == "libero" else "observation/joint_position"
        bad[bad_state] = np.zeros(3)
        try:
            client.infer(bad)
            check(False, f"{policy}: a bad observation was answered")
        except RuntimeError as e:
            print(f"{policy}: the client raised: {str(e)!r}", flush=True)
            check(bad_state in str(e) and "Traceback" not in str(e), f"{policy}: the error names {bad_state}")
        # The server keeps serving.
        again = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port)
        check(again.infer(observations[0])["actions"].shape == (H, dims), f"{policy}: served after the error")
    finally:
        proc.terminate()
        proc.wait(timeout=30)

    # What the library returns for the same messages stepped alone.
    files = []
    for i, o in enumerate(observations):
        f = tmp / f"{policy}-{i}.msgpack"
        f.write_bytes(msgpack_numpy.packb(o))
        files.append(str(f))
    out = subprocess.run([BIN, "serve", *serve_args(ckpt, policy), "--offline", *files],
                         check=True, capture_output=True, text=True).stdout
    want = json.loads(out)
    for i, (r, w) in enumerate(zip(replies, want)):
        expect = np.array(w["actions"], dtype=np.float32)
        check(np.array_equal(r["actions"], expect),
              f"{policy}: call {i} actions differ from the library's (max |diff| "
              f"{np.abs(r['actions'] - expect).max() if expect.shape == r['actions'].shape else 'shape'})")
        check(r["d2vla"]["kind"] == w["kind"] and r["d2vla"]["t"] == w["t"], f"{policy}: call {i} kind and t")


def main():
    with tempfile.TemporaryDirectory() as d:
        tmp = pathlib.Path(d)
        ckpt = tmp / "tiny.safetensors"
        subprocess.run([BIN, "init", "--preset", "tiny", "--out", str(ckpt)], check=True, capture_output=True)
        run_preset(tmp, ckpt, "libero", libero_obs, 7)
        run_preset(tmp, ckpt, "droid", droid_obs, 8)
    print(f"openpi-client: {passed} passed, {failed} failed", flush=True)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
