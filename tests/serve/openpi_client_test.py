"""openpi's own client (PyPI `openpi-client`) against `d2vla serve`.

For the LIBERO and DROID presets: a server on a tiny random checkpoint is
started on a free loopback port, `WebsocketClientPolicy` connects unchanged,
the metadata arrives, LIBERO- and DROID-shaped observations (as openpi's
example clients build them) come back as `actions` of the preset's shape, and
the actions equal what the library returns for the same messages stepped
alone (`d2vla serve --offline`, the same inputs and seed). Then a bad
observation: the client raises with the server's message, and a new client
is served.

What an operator runs it by, shown through the same client:
- readiness: the port is bound before the model loads (a second server on
  it fails within seconds), `/healthz` answers 503 `{"status": "loading"}`
  then 200, and a client that connected while loading is served;
- the metadata's `d2vla` map; the log lines (text and JSON, RUST_LOG debug
  for every call), the API key never in them;
- seeds: two episodes with the same inputs differ, and a restarted server
  with the same `--seed` answers the same client bit for bit;
- `--default-prompt`: an observation without `prompt` is served;
- an oversized message: the client raises `RuntimeError` with the server's
  words, and the server serves on;
- `--record`: SIGTERM stops the server with exit 0 after writing the open
  episodes, and `d2vla replay` of a record gives the served model and robot
  actions bit for bit; a full disk (a 64 KiB tmpfs, where one can be
  mounted) and an unwritable record folder are warnings and the server
  serves on; SIGTERM while loading exits 0 at once;
- `--rtc`: the client sends `executed` and `rtc_delay`, the replies say the
  d and e used, and `d2vla replay` of the record gives the served actions
  bit for bit.

Run by tests/serve/run_client_test.sh (D2VLA_BIN: the d2vla binary).
"""

import json
import os
import pathlib
import re
import signal
import struct
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request

import numpy as np
from openpi_client import msgpack_numpy
from openpi_client import websocket_client_policy

ROOT = pathlib.Path(__file__).resolve().parents[2]
BIN = os.environ.get("D2VLA_BIN", str(ROOT / "target" / "debug" / "d2vla"))
BACKEND = os.environ.get("D2VLA_TEST_BACKENDS", "vulkan").split(",")[0].strip()
TOKENIZER = ROOT / "tests" / "fixtures" / "tokenizer" / "test.model"
H, D = 8, 32  # the tiny preset's horizon and model action dim
SEED = 5
KEY = "s3cret-key"

passed = 0
failed = 0


def check(cond, what):
    global passed, failed
    if cond:
        passed += 1
    else:
        failed += 1
        print(f"FAIL: {what}", flush=True)


def norm_stats(policy):
    return ROOT / "tests" / "fixtures" / "policy" / f"{policy}_norm_stats.json"


def serve_args(ckpt, policy):
    return [
        "--checkpoint", str(ckpt),
        "--norm-stats", str(norm_stats(policy)),
        "--policy", policy,
        "--backend", BACKEND,
        "--tokenizer", str(TOKENIZER),
    ]


def healthz(port):
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()


class Server:
    """`d2vla serve` on a free port: its first stdout line gives the port
    (printed when bound, before loading); stderr (the logs) goes to a file."""

    def __init__(self, tmp, name, ckpt, policy, extra=(), env=None):
        self.log_path = tmp / f"{name}.log"
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            [BIN, "serve", *serve_args(ckpt, policy), "--port", "0", *extra],
            stdout=subprocess.PIPE, stderr=self.log, text=True,
            env={**os.environ, **(env or {})},
        )
        line = self.proc.stdout.readline()
        self.bound_at = time.time()
        m = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
        if not m:
            self.proc.kill()
            raise RuntimeError(f"d2vla serve did not start: {line!r} ({self.logs()})")
        print(line.strip(), flush=True)
        self.port = int(m.group(1))

    def wait_ready(self):
        line = self.proc.stdout.readline()
        print(line.strip(), flush=True)
        return line

    def logs(self):
        if not self.log.closed:
            self.log.flush()
        return self.log_path.read_text()

    def stop(self):
        """SIGTERM: the exit code and the seconds it took."""
        t = time.time()
        self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout=40)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = "killed after 40 s"
        self.log.close()
        return rc, time.time() - t

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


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


def script(make):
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
    return observations


def offline(tmp, ckpt, policy, observations, extra=()):
    """What the library returns for the messages stepped alone (connection 0)."""
    files = []
    for i, o in enumerate(observations):
        f = tmp / f"{policy}-{i}.msgpack"
        f.write_bytes(msgpack_numpy.packb(o))
        files.append(str(f))
    out = subprocess.run([BIN, "serve", *serve_args(ckpt, policy), "--seed", str(SEED), *extra,
                          "--offline", *files], check=True, capture_output=True, text=True).stdout
    return json.loads(out)


def read_safetensors(path):
    """The tensors of a safetensors file as numpy arrays (its header, then data)."""
    raw = pathlib.Path(path).read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    out = {}
    dtypes = {"F32": np.float32, "I32": np.int32, "U8": np.uint8}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        a, b = t["data_offsets"]
        out[name] = np.frombuffer(raw[8 + n + a:8 + n + b], dtype=dtypes[t["dtype"]]).reshape(t["shape"])
    return out, header.get("__metadata__", {})


def compare_offline(policy, replies, want):
    for i, (r, w) in enumerate(zip(replies, want)):
        expect = np.array(w["actions"], dtype=np.float32)
        check(np.array_equal(r["actions"], expect),
              f"{policy}: call {i} actions differ from the library's (max |diff| "
              f"{np.abs(r['actions'] - expect).max() if expect.shape == r['actions'].shape else 'shape'})")
        check(r["d2vla"]["kind"] == w["kind"] and r["d2vla"]["t"] == w["t"], f"{policy}: call {i} kind and t")


def early_client(server, policy, api_key=None):
    """/healthz and a client while the engine loads; the client is served when ready."""
    status, body = healthz(server.port)
    asked = time.time() - server.bound_at
    print(f"{policy}: /healthz {asked:.2f} s after the bind: {status} {body.strip()}", flush=True)
    if asked < 1.0:  # the tiny engine takes seconds to compile its pipelines
        check(status == 503 and json.loads(body).get("status") == "loading",
              f"{policy}: /healthz while loading is 503 loading: {status} {body}")
    client = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", server.port, api_key=api_key)
    server.wait_ready()
    check(healthz(server.port) == (200, "OK\n"), f"{policy}: /healthz 200 when ready")
    return client


def run_libero(tmp, ckpt):
    policy, dims = "libero", 7
    observations = script(libero_obs)
    records = tmp / "records"
    server = Server(tmp, "libero", ckpt, policy, [
        "--seed", str(SEED), "--default-prompt", "put the bowl away", "--record", str(records),
        "--max-message-mib", "1", "--api-key", KEY])
    try:
        # A second server on the same port fails at once, before loading.
        t = time.time()
        twin = subprocess.run([BIN, "serve", *serve_args(ckpt, policy), "--port", str(server.port)],
                              capture_output=True, text=True, timeout=60)
        took = time.time() - t
        print(f"{policy}: a second server on the port: exit {twin.returncode} in {took:.2f} s: "
              f"{twin.stderr.strip().splitlines()[-1] if twin.stderr.strip() else ''}", flush=True)
        check(twin.returncode != 0 and "cannot listen" in twin.stderr and took < 10,
              f"{policy}: a used port is an error within seconds")

        client = early_client(server, policy, api_key=KEY)
        meta = client.get_server_metadata()
        d = meta.get("d2vla", {})
        print(f"{policy}: metadata {meta}", flush=True)
        check(d.get("action_horizon") == H and d.get("execute") == 5 and d.get("robot_action_dim") == dims
              and d.get("policy") == "libero" and d.get("seed") == SEED and d.get("mode") == "d2vla"
              and d.get("V") == 15 and d.get("image_size") == 56, f"{policy}: the metadata's d2vla map")

        replies = [client.infer(o) for o in observations]
        for i, r in enumerate(replies):
            a = r["actions"]
            check(isinstance(a, np.ndarray) and a.dtype == np.float32 and a.shape == (H, dims),
                  f"{policy}: call {i} actions {getattr(a, 'dtype', None)} {getattr(a, 'shape', None)}")
            check({"infer_ms", "queue_ms"} <= set(r["server_timing"]) and "infer_ms" in r["policy_timing"],
                  f"{policy}: call {i} timings {r['server_timing']}")
            check(("prev_total_ms" in r["server_timing"]) == (i > 0),
                  f"{policy}: call {i} prev_total_ms from the second reply on")
        news = [r["d2vla"]["new_episode"] for r in replies]
        check(news == [True, False, False, True, True, False, False],
              f"{policy}: new episodes on connect, reset and a new prompt: {news}")
        print(f"{policy}: kinds {[r['d2vla']['kind'] for r in replies]}, t {[r['d2vla']['t'] for r in replies]}",
              flush=True)

        # `executed`: the robot ran 2 actions of the last chunk, not E = 5.
        uneven = client.infer({**observations[6], "executed": 2})
        check(uneven["d2vla"]["t"] == replies[6]["d2vla"]["t"] + 2,
              f"{policy}: executed 2 moves t by 2: {uneven['d2vla']['t']}")
        try:
            websocket_client_policy.WebsocketClientPolicy("127.0.0.1", server.port, api_key=KEY).infer(
                {**observations[0], "executed": 0})
            check(False, f"{policy}: executed 0 was answered")
        except RuntimeError as e:
            check("`executed`" in str(e), f"{policy}: executed 0 is an error naming the key: {e}")

        # Seeds: the same inputs as the first call of two new episodes draw
        # different noise.
        again = [client.infer({**observations[0], "reset": True}) for _ in range(2)]
        check(not np.array_equal(again[0]["actions"], again[1]["actions"]),
              f"{policy}: two episodes with the same inputs differ")
        # --default-prompt: an observation without `prompt`.
        no_prompt = {k: v for k, v in observations[0].items() if k != "prompt"}
        check(client.infer(no_prompt)["actions"].shape == (H, dims), f"{policy}: served without a prompt")

        # An oversized message: openpi's client raises the server's words.
        big = dict(observations[0])
        big["observation/image"] = np.zeros((1024, 1024, 3), dtype=np.uint8)
        try:
            websocket_client_policy.WebsocketClientPolicy("127.0.0.1", server.port, api_key=KEY).infer(big)
            check(False, f"{policy}: an oversized message was answered")
        except RuntimeError as e:
            print(f"{policy}: oversized: the client raised RuntimeError: {str(e)!r}", flush=True)
            check("over the 1048576-byte limit" in str(e), f"{policy}: the RuntimeError names the limit")
        except Exception as e:  # noqa: BLE001 — what openpi's client saw instead
            check(False, f"{policy}: oversized: {type(e).__name__}: {e}")

        # A bad observation: openpi's client raises with the server's text.
        bad = dict(observations[0])
        bad["observation/state"] = np.zeros(3)
        try:
            websocket_client_policy.WebsocketClientPolicy("127.0.0.1", server.port, api_key=KEY).infer(bad)
            check(False, f"{policy}: a bad observation was answered")
        except RuntimeError as e:
            print(f"{policy}: the client raised: {str(e)!r}", flush=True)
            check("observation/state" in str(e) and "Traceback" not in str(e), f"{policy}: the error names the key")
        # The server keeps serving.
        other = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", server.port, api_key=KEY)
        check(other.infer(observations[0])["actions"].shape == (H, dims), f"{policy}: served after the errors")

        # The graceful stop: exit 0, with `client` still connected mid-episode.
        rc, took = server.stop()
        print(f"{policy}: SIGTERM: exit {rc} in {took:.2f} s", flush=True)
        check(rc == 0, f"{policy}: SIGTERM exits 0 (got {rc})")
    finally:
        server.kill()
    logs = server.logs()
    check(re.search(r"connection opened.*peer=127\.0\.0\.1:\d+", logs) is not None, f"{policy}: log: connection opened")
    check(re.search(r"connection closed.*calls=\d+.*episodes=\d+", logs) is not None, f"{policy}: log: connection closed")
    check("connection closed: refused" in logs and "over the 1048576-byte limit" in logs,
          f"{policy}: log: the refusal's reason")
    check(f"seed={SEED}" in logs and "loaded" in logs, f"{policy}: log: the load and the seed")
    check(KEY not in logs, f"{policy}: the API key is never logged")

    # The library's answers, and the records replayed.
    want = offline(tmp, ckpt, policy, observations)
    compare_offline(policy, replies, want)
    files = sorted(p.name for p in records.iterdir())
    print(f"{policy}: records {files}", flush=True)
    check(not any(f.endswith(".partial") for f in files), f"{policy}: no half-written record")
    first = [f for f in files if f.endswith("-conn0-ep0.safetensors")]
    check(len(first) == 1 and any(f.endswith("-conn0-ep5.safetensors") for f in files),
          f"{policy}: connection 0's episodes 0 … 5 recorded (the last at the stop)")
    if first:
        out = tmp / "replayed.safetensors"
        subprocess.run([BIN, "replay", "--checkpoint", str(ckpt), "--episode", str(records / first[0]),
                        "--out", str(out), "--backend", BACKEND, "--policy", policy,
                        "--norm-stats", str(norm_stats(policy))], check=True, capture_output=True)
        got, _ = read_safetensors(out)
        model = np.array([w["model_actions"] for w in want[:3]], dtype=np.float32)
        robot = np.array([r["actions"] for r in replies[:3]])
        check(np.array_equal(got["actions"], model), f"{policy}: the replayed record's model actions, bit for bit")
        check(np.array_equal(got["actions_robot"], robot), f"{policy}: the replayed record's robot actions, bit for bit")
        _, meta = read_safetensors(records / first[0])
        check(meta.get("d2vla.policy") == "libero" and "d2vla.norm_stats" in meta,
              f"{policy}: the record names its policy and norm stats")

    # A restarted server with the same seed answers the same client bit for
    # bit; a full disk (a 64 KiB tmpfs, where this may mount one) is a
    # warning and serving goes on.
    full = tmp / "full"
    full.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(full)],
                             capture_output=True).returncode == 0
    if not mounted:
        print(f"{policy}: full disk: cannot mount a tmpfs here; the folder is unwritable instead", flush=True)
    server = Server(tmp, "libero-again", ckpt, policy, [
        "--seed", str(SEED), "--record", str(full) if mounted else "/dev/null/records"])
    try:
        client = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", server.port)
        server.wait_ready()
        repeat = [client.infer(o) for o in observations]
        check(all(np.array_equal(a["actions"], b["actions"]) for a, b in zip(replies, repeat)),
              f"{policy}: a restarted server with --seed {SEED} repeats every action")
        del client
        rc, _ = server.stop()
        check(rc == 0, f"{policy}: SIGTERM exits 0 (got {rc})")
    finally:
        server.kill()
        if mounted:
            subprocess.run(["umount", str(full)], capture_output=True)
    logs = server.logs()
    full_disk = "No space left" in logs if mounted else "record folder cannot be written" in logs
    check(full_disk and "cannot write the episode record" in logs,
          f"{policy}: a full disk is a warning, and serving went on")


def run_droid(tmp, ckpt):
    policy, dims = "droid", 8
    observations = script(droid_obs)
    server = Server(tmp, "droid", ckpt, policy, ["--seed", str(SEED), "--log-format", "json",
                                                 "--record", "/dev/null/records"],
                    env={"RUST_LOG": "d2vla=debug"})
    try:
        client = early_client(server, policy)
        check(client.get_server_metadata().get("d2vla", {}).get("robot_action_dim") == dims,
              f"{policy}: the metadata's action dims")
        replies = [client.infer(o) for o in observations]
        for i, r in enumerate(replies):
            check(r["actions"].shape == (H, dims), f"{policy}: call {i} actions {r['actions'].shape}")
        rc, _ = server.stop()
        check(rc == 0, f"{policy}: SIGTERM exits 0 (got {rc})")
    finally:
        server.kill()
    lines = [json.loads(line) for line in server.logs().splitlines() if line.startswith("{")]
    messages = [line.get("fields", {}).get("message", "") for line in lines]
    d2vla_lines = [line for line in server.logs().splitlines() if "d2vla::" in line]
    check(len(lines) > 0 and all(line.startswith("{") for line in d2vla_lines), f"{policy}: the log lines are JSON")
    check("connection opened" in messages, f"{policy}: JSON log: connection opened")
    check(any(m.startswith("the record folder cannot be written") for m in messages),
          f"{policy}: an unwritable record folder is a warning, and serving goes on")
    calls = [line["fields"] for line in lines if line.get("fields", {}).get("message") == "call"]
    check(len(calls) == len(observations) and all({"kind", "t", "prepare_ms", "queue_ms", "infer_ms"} <= set(c) for c in calls),
          f"{policy}: RUST_LOG=debug logs every call with its kind, t and times ({len(calls)} lines)")
    compare_offline(policy, replies, offline(tmp, ckpt, policy, observations))


def run_rtc(tmp, ckpt):
    """`--rtc`: openpi's client sends `executed` and `rtc_delay`; the replies
    say the d and e the server used (d from `rtc_delay`, else the measured
    latency × --control-hz capped at e), and `d2vla replay` of the recorded
    episode gives the served actions bit for bit."""
    policy, dims = "libero", 7
    rng = np.random.default_rng(11)
    observations = [libero_obs(rng, "stack the blocks") for _ in range(4)]
    records = tmp / "rtc-records"
    server = Server(tmp, "rtc", ckpt, policy, [
        "--seed", str(SEED), "--record", str(records), "--rtc", "--rtc-schedule", "linear",
        "--rtc-max-guidance", "3", "--control-hz", "1000"])
    try:
        server.wait_ready()
        client = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", server.port)
        d = client.get_server_metadata().get("d2vla", {})
        check(d.get("rtc") is True and d.get("rtc_schedule") == "linear" and d.get("rtc_max_guidance") == 3.0
              and d.get("control_hz") == 1000.0, f"rtc: the metadata's RTC settings: {d}")
        # (extras, the d, e and source the reply must say); H = 8, E = 5.
        calls = [
            ({}, None),
            ({"executed": 3, "rtc_delay": 2}, (2, 5, "rtc_delay")),
            ({"executed": 4}, (4, 4, "latency")),  # any latency is ≥ 4 ms: capped at e
            ({"rtc_delay": np.int64(1)}, (1, 3, "rtc_delay")),
        ]
        sent = [{**o, **extra} for o, (extra, _) in zip(observations, calls)]
        replies = []
        for o, (_, want) in zip(sent, calls):
            r = client.infer(o)
            got = r["d2vla"].get("rtc")
            got = None if got is None else (got["d"], got["e"], got["delay_from"])
            check(got == want, f"rtc: call {len(replies)} d, e: {got}, expected {want}")
            check(r["actions"].shape == (H, dims), f"rtc: call {len(replies)} actions {r['actions'].shape}")
            replies.append(r)
        try:
            websocket_client_policy.WebsocketClientPolicy("127.0.0.1", server.port).infer(
                {**observations[0], "rtc_delay": 99})
            check(False, "rtc: rtc_delay 99 was answered")
        except RuntimeError as e:
            check("`rtc_delay`" in str(e) and "0..=8" in str(e), f"rtc: a bad rtc_delay is an error naming the key: {e}")
        rc, _ = server.stop()
        check(rc == 0, f"rtc: SIGTERM exits 0 (got {rc})")
    finally:
        server.kill()
    first = sorted(p for p in records.iterdir() if p.name.endswith("-conn0-ep0.safetensors"))
    check(len(first) == 1, f"rtc: the episode was recorded: {sorted(p.name for p in records.iterdir())}")
    if first:
        rec, meta = read_safetensors(first[0])
        check(rec["rtc_delay"].tolist() == [-1, 2, 4, 1] and rec["rtc_prefix_end"].tolist() == [0, 5, 4, 3],
              f"rtc: the record's rtc_delay {rec['rtc_delay'].tolist()}, rtc_prefix_end {rec['rtc_prefix_end'].tolist()}")
        options = json.loads(meta.get("d2vla.options", "{}"))
        check(options.get("rtc_schedule") == "linear" and options.get("rtc_max_guidance") == 3.0,
              f"rtc: the record's options {options}")
        out = tmp / "rtc-replayed.safetensors"
        subprocess.run([BIN, "replay", "--checkpoint", str(ckpt), "--episode", str(first[0]),
                        "--out", str(out), "--backend", BACKEND, "--policy", policy,
                        "--norm-stats", str(norm_stats(policy))], check=True, capture_output=True)
        got, _ = read_safetensors(out)
        robot = np.array([r["actions"] for r in replies])
        check(np.array_equal(got["actions_robot"], robot),
              "rtc: the replayed record gives the served robot actions bit for bit")


def stop_while_loading(tmp, ckpt):
    """SIGTERM before the engine is ready: exit 0 at once, not after the load."""
    server = Server(tmp, "early-stop", ckpt, "libero")
    try:
        # The signal handlers are set up before the port's line is printed.
        rc, took = server.stop()
        print(f"stop while loading: exit {rc} in {took:.2f} s", flush=True)
        check(rc == 0 and took < 5, f"SIGTERM while loading exits 0 at once (exit {rc}, {took:.1f} s)")
    finally:
        server.kill()


def main():
    with tempfile.TemporaryDirectory() as d:
        tmp = pathlib.Path(d)
        ckpt = tmp / "tiny.safetensors"
        subprocess.run([BIN, "init", "--preset", "tiny", "--out", str(ckpt)], check=True, capture_output=True)
        stop_while_loading(tmp, ckpt)
        t = time.time()
        run_libero(tmp, ckpt)
        print(f"libero: {time.time() - t:.1f} s", flush=True)
        t = time.time()
        run_droid(tmp, ckpt)
        print(f"droid: {time.time() - t:.1f} s", flush=True)
        t = time.time()
        run_rtc(tmp, ckpt)
        print(f"rtc: {time.time() - t:.1f} s", flush=True)
    print(f"openpi-client: {passed} passed, {failed} failed", flush=True)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
