"""A fleet on 127.0.0.1: two `d2vla serve` processes behind HAProxy
(deploy/haproxy.cfg, unchanged), four openpi clients through it. Each client
is served; HAProxy's leastconn puts two on each server. One server is
killed (SIGKILL, as a crash): the clients on it fail their next call,
reconnect through the balancer, and are served by the live server in a new
episode; the others keep their episodes. Bounded in time (each wait has a
deadline); every process it started is stopped.

Run by tests/serve/run_client_test.sh (needs `haproxy` on the PATH).
"""

import os
import pathlib
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request

import numpy as np
from openpi_client import websocket_client_policy

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from openpi_client_test import BIN, ROOT, H, Server, check, libero_obs  # noqa: E402
import openpi_client_test as common  # noqa: E402

CLIENTS = 4


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_healthy(port, deadline_s=20):
    end = time.time() + deadline_s
    while time.time() < end:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2) as r:
                if r.status == 200:
                    return True
        except Exception:  # noqa: BLE001 — not up yet
            pass
        time.sleep(0.2)
    return False


def opened(server):
    return server.logs().count("connection opened")


def main():
    t0 = time.time()
    with tempfile.TemporaryDirectory() as d:
        tmp = pathlib.Path(d)
        ckpt = tmp / "tiny.safetensors"
        subprocess.run([BIN, "init", "--preset", "tiny", "--out", str(ckpt)], check=True, capture_output=True)
        servers, haproxy = [], None
        try:
            servers = [Server(tmp, f"gpu{i}", ckpt, "libero", ["--seed", str(i)]) for i in range(2)]
            for s in servers:
                s.wait_ready()
            fleet = free_port()
            env = {**os.environ, "FLEET_BIND": f"127.0.0.1:{fleet}",
                   "SERVER_0": f"127.0.0.1:{servers[0].port}", "SERVER_1": f"127.0.0.1:{servers[1].port}"}
            haproxy = subprocess.Popen(["haproxy", "-db", "-f", str(ROOT / "deploy" / "haproxy.cfg")], env=env,
                                       stdout=subprocess.DEVNULL, stderr=open(tmp / "haproxy.log", "w"))
            check(wait_healthy(fleet), "the balancer answers /healthz 200")
            # Both servers marked up (rise 2 at 1 s) before the robots come.
            time.sleep(2.5)
            rng = np.random.default_rng(3)
            clients = []
            for c in range(CLIENTS):
                clients.append(websocket_client_policy.WebsocketClientPolicy("127.0.0.1", fleet))
            first = [cl.infer(libero_obs(rng, f"task {c}")) for c, cl in enumerate(clients)]
            check(all(r["actions"].shape == (H, 7) for r in first), "four clients served through HAProxy")
            counts = [opened(s) for s in servers]
            print(f"fleet: connections per server {counts}", flush=True)
            check(counts == [2, 2], f"leastconn: two clients on each server, got {counts}")

            # A server dies.
            servers[0].proc.send_signal(signal.SIGKILL)
            servers[0].proc.wait(timeout=10)
            reconnected = 0
            for c in range(CLIENTS):
                obs = libero_obs(rng, f"task {c}")
                try:
                    r = clients[c].infer(obs)
                    check(not r["d2vla"]["new_episode"], f"client {c}: a live server keeps its episode")
                except Exception as e:  # noqa: BLE001 — its server died under it
                    print(f"fleet: client {c}: {type(e).__name__}; reconnecting", flush=True)
                    end = time.time() + 20
                    while True:
                        try:
                            clients[c] = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", fleet)
                            r = clients[c].infer(obs)
                            break
                        except Exception:  # noqa: BLE001 — the balancer not yet aware
                            if time.time() > end:
                                raise
                            time.sleep(0.5)
                    reconnected += 1
                    check(r["d2vla"]["new_episode"], f"client {c}: a new episode on the live server")
                check(r["actions"].shape == (H, 7), f"client {c}: served again after the failover")
            check(reconnected == 2, f"the dead server's two clients reconnected (got {reconnected})")
            check(opened(servers[1]) == 4, "the live server now has all four")
            rc, _ = servers[1].stop()
            check(rc == 0, f"the live server stops with exit 0 (got {rc})")
        finally:
            if haproxy is not None:
                haproxy.terminate()
                try:
                    haproxy.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    haproxy.kill()
            for s in servers:
                s.kill()
    print(f"fleet: {time.time() - t0:.1f} s", flush=True)
    print(f"fleet: {common.passed} passed, {common.failed} failed", flush=True)
    sys.exit(1 if common.failed else 0)


if __name__ == "__main__":
    main()
