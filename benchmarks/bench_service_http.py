"""The service over HTTP: uvicorn, 1 worker, 8 concurrent keep-alive clients; figures side by side in one run.

    .venv/bin/python benchmarks/bench_service_http.py                 # paper-size policy, 3 rounds of 4 s
    .venv/bin/python benchmarks/bench_service_http.py --seconds 2 --rounds 2

One server process serves the app of ``create_app()`` plus ``POST /bench/constant``, which reads the same body and
answers a constant, pre-encoded response of the same size (the ceiling for any route of this framework and server),
routed at the control route's cost (benchmarks/constant_route.py).
Rounds alternate between the endpoints, so the machine's load hits each alike. Printed: requests/s, p50 and p99
latency and the server process's CPU time per request (from /proc) per endpoint, the ratio control/constant,
trajectories/s of the batch route (64 per request), also per second of server CPU, and of the same 64 through the
Open Inference Protocol's binary tensor extension, and the resident memory (VmRSS, VmHWM) of ``python -m service``
itself with one model after traffic. The floor: 1,500 control requests/s on one worker.

``--baseline DIR`` measures a second work tree's server in the same rounds (tree after tree, endpoint after
endpoint) and prints this tree's figures against it:

    git worktree add --detach /tmp/base <commit>
    .venv/bin/python benchmarks/bench_service_http.py --baseline /tmp/base

The load generator is a lean asyncio HTTP/1.1 client in this process (pre-built requests, no HTTP library), on the
same machine as the server: on 2 cores, client and server share the CPU.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fastapi import Request

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.constant_route import add_constant_route  # noqa: E402
from scripts.with_service import free_port, stop_service, wait_ready  # noqa: E402

FLOOR_CONTROL_PER_S = 1_500.0
"""Requests per second ``POST /v1/control`` must answer on one worker at 8 clients (issue 24)."""
TARGET_P99_MS = 15.0
TARGET_RSS_MB = 150.0


def serve(model_dir: Path, port: int, http: str) -> None:
    """Run the benchmark server (the service app plus /bench/constant) until killed."""
    import orjson
    import uvicorn

    from service.main import create_app
    from service.settings import Settings

    app = create_app(Settings(model_dir=model_dir))
    constant: dict[str, bytes] = {}

    def answer(request: Request) -> bytes:
        if "body" not in constant:  # a real answer's bytes, encoded once
            policy = request.app.state.registry.get(None)
            controls = [[0.5] * policy.nu for _ in range(policy.horizon)]
            constant["body"] = orjson.dumps({"controls": controls, "model": policy.ref, "clipped": 0,
                                             "fallback": None, "request_id": "0" * 32})
        return constant["body"]

    add_constant_route(app, answer)

    uvicorn.run(app, host="127.0.0.1", port=port, workers=1, access_log=False, log_level="warning", http=http)


def _request(path: str, body: bytes, headers: dict[str, str] | None = None) -> bytes:
    extra = "".join(f"{k}: {v}\r\n" for k, v in (headers or {"Content-Type": "application/json"}).items())
    return (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{extra}"
            f"Content-Length: {len(body)}\r\n\r\n").encode() + body


async def _one_client(port: int, request: bytes, stop_at: float, latencies: list[float]) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        while time.perf_counter() < stop_at:
            start = time.perf_counter()
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            status = int(head[9:12])
            length = 0
            for line in head.split(b"\r\n"):
                if line[:15].lower() == b"content-length:":
                    length = int(line[15:])
            await reader.readexactly(length)
            if status != 200:
                raise RuntimeError(f"status {status}: {head[:200]!r}")
            latencies.append(time.perf_counter() - start)
    finally:
        writer.close()


async def load(port: int, request: bytes, *, clients: int, seconds: float) -> list[float]:
    """Latencies (s) of every request answered by ``clients`` connections in ``seconds``."""
    latencies: list[float] = []
    stop_at = time.perf_counter() + seconds
    await asyncio.gather(*(_one_client(port, request, stop_at, latencies) for _ in range(clients)))
    return latencies


def _rss_mb(pid: int) -> tuple[float, float]:
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        fields[key] = value.strip()
    return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far, s (its threads included)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measure_rss(model_dir: Path, body: bytes, repo: Path = REPO) -> tuple[float, float]:
    """VmRSS and VmHWM (MB) of ``python -m service`` of ``repo`` with the models of ``model_dir``, after 200
    requests."""
    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "service", "--model-dir", str(model_dir), "--port", str(port),
                                "--workers", "1"], cwd=repo, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_ready(f"http://127.0.0.1:{port}/readyz", process, timeout_s=60.0)
        asyncio.run(load(port, _request("/v1/control", body), clients=4, seconds=1.0))
        return _rss_mb(process.pid)
    finally:
        stop_service(process)


def start_server(repo: Path, model_dir: Path, http: str) -> tuple[subprocess.Popen[bytes], int]:
    """The benchmark server of ``repo`` (its own copy of this script, so its own ``service``), ready; and its
    port."""
    port = free_port()
    server = subprocess.Popen([sys.executable, str(repo / "benchmarks" / "bench_service_http.py"), "--serve",
                               str(model_dir), "--port", str(port), "--http", http],
                              cwd=repo, env={**os.environ, "PYTHONPATH": str(repo)}, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        wait_ready(f"http://127.0.0.1:{port}/readyz", server, timeout_s=60.0)
    except BaseException:
        stop_service(server)
        raise
    return server, port


class Figures:
    """One tree's measurements: latencies per round and endpoint, the server's CPU time per endpoint."""

    def __init__(self, names: list[str], seconds: float, batch: int) -> None:
        self.latencies: dict[str, list[list[float]]] = {name: [] for name in names}
        self.cpu: dict[str, float] = dict.fromkeys(names, 0.0)
        self.seconds, self.batch = seconds, batch
        self.rss = self.hwm = 0.0

    def rate(self, name: str) -> float:
        """Median over the rounds of the requests answered per second."""
        return statistics.median(len(r) / self.seconds for r in self.latencies[name])

    def pct(self, name: str, q: float) -> float:
        """The ``q`` quantile of the latencies of every round, ms."""
        merged = sorted(x for r in self.latencies[name] for x in r)
        return merged[min(len(merged) - 1, int(q * len(merged)))] * 1e3

    def cpu_ms(self, name: str) -> float:
        """The server's CPU time per answered request, ms."""
        return self.cpu[name] / max(1, sum(len(r) for r in self.latencies[name])) * 1e3


def report(label: str, f: Figures) -> None:
    """Print one tree's figures and how they stand against the floors and targets."""
    print(f"  {label}:")
    for name, text in (("control", "POST /v1/control"), ("constant", "POST /bench/constant (reads body)"),
                       ("batch", f"POST /v1/control/batch x{f.batch}"),
                       ("binary", f"POST /v2/.../infer binary, B={f.batch}")):
        print(f"    {text:<36} {f.rate(name):8.0f} req/s   p50 {f.pct(name, 0.5):6.2f} ms   p99 "
              f"{f.pct(name, 0.99):6.2f} ms   server CPU {f.cpu_ms(name):6.3f} ms/request")
    control, p99 = f.rate("control"), f.pct("control", 0.99)
    print(f"    control throughput                   {control:8.0f} req/s  floor >= {FLOOR_CONTROL_PER_S:,.0f}  "
          f"{'OK' if control >= FLOOR_CONTROL_PER_S else 'MISSED'}")
    print(f"    control / constant throughput        {control / f.rate('constant'):8.2f}")
    print(f"    control p99                          {p99:8.2f} ms  target <= {TARGET_P99_MS:.0f} ms  "
          f"{'OK' if p99 <= TARGET_P99_MS else 'MISSED'}")
    print(f"    batch route                          {f.rate('batch') * f.batch:8.0f} trajectories/s, "
          f"{f.batch / (f.cpu_ms('batch') * 1e-3):.0f} per server CPU-second")
    print(f"    v2 infer, binary tensors             {f.rate('binary') * f.batch:8.0f} trajectories/s")
    print(f"    python -m service, 1 worker, 1 model VmRSS {f.rss:6.1f} MB, peak VmHWM {f.hwm:6.1f} MB  target <= "
          f"{TARGET_RSS_MB:.0f} MB  {'OK' if f.hwm <= TARGET_RSS_MB else 'MISSED'}")


def run(args: argparse.Namespace) -> int:
    import orjson

    from tests.fixtures.onnx_models import binary_infer_body, random_request, write_policy_onnx

    dims = {"ny": args.ny, "nu": args.nu, "nd": args.nd, "past_window": args.past_window, "horizon": args.horizon}
    trees = {"this tree": REPO, **({f"baseline {args.baseline}": args.baseline.resolve()} if args.baseline else {})}
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = Path(tmp)
        if args.policy == "exported":
            from bench_service_inprocess import exported_policy  # this directory is on sys.path

            exported_policy(model_dir / "policy.onnx", dims, (100, 100, 100, 100), 0)
        else:
            write_policy_onnx(model_dir / "policy.onnx", **dims, kind="mlp")
        body = orjson.dumps(random_request(**dims, seed=0))
        batch_bodies = [random_request(**dims, seed=s) for s in range(args.batch)]
        batch = orjson.dumps({"requests": batch_bodies})
        binary, binary_headers = binary_infer_body(batch_bodies)
        requests = {"control": _request("/v1/control", body), "constant": _request("/bench/constant", body),
                    "batch": _request("/v1/control/batch", batch),
                    "binary": _request("/v2/models/policy/infer", binary, binary_headers)}
        figures = {label: Figures(list(requests), args.seconds, args.batch) for label in trees}
        servers: dict[str, tuple[subprocess.Popen[bytes], int]] = {}
        try:
            for label, repo in trees.items():
                servers[label] = start_server(repo, model_dir, args.http)
                asyncio.run(load(servers[label][1], requests["control"], clients=args.clients, seconds=1.0))
            for _ in range(args.rounds):  # the trees alternate, and the endpoints within each, so load hits all alike
                for label, (server, port) in servers.items():
                    for name, request in requests.items():
                        before = _cpu_seconds(server.pid)
                        figures[label].latencies[name].append(asyncio.run(load(port, request, clients=args.clients,
                                                                                seconds=args.seconds)))
                        figures[label].cpu[name] += _cpu_seconds(server.pid) - before
        finally:
            for server, _ in servers.values():
                stop_service(server)
        for label, repo in trees.items():
            figures[label].rss, figures[label].hwm = measure_rss(model_dir, body, repo)

    print(f"service HTTP benchmark ({args.policy} policy): uvicorn 1 worker (http={args.http}), "
          f"{args.clients} concurrent keep-alive clients, "
          f"{args.rounds} rounds x {args.seconds:g} s per endpoint and tree; ny={args.ny} nu={args.nu} nd={args.nd} "
          f"P={args.past_window} N={args.horizon}; body {len(body)} B, batch body {len(batch)} B; "
          f"load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    for label, f in figures.items():
        report(label, f)
    if args.baseline:
        new, old = figures["this tree"], figures[f"baseline {args.baseline}"]
        print("  this tree / baseline (medians over the rounds):")
        for name, text, scale in (("control", "POST /v1/control, req/s", 1), ("constant", "constant route, req/s", 1),
                                  ("batch", "batch route, trajectories/s", args.batch),
                                  ("binary", "v2 binary, trajectories/s", args.batch)):
            print(f"    {text:<30} {old.rate(name) * scale:9.0f} -> {new.rate(name) * scale:9.0f}   "
                  f"ratio {new.rate(name) / old.rate(name):5.2f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ny", type=int, default=6, help="zones (outputs), default 6")
    parser.add_argument("--nu", type=int, default=7, help="inputs, default 7")
    parser.add_argument("--nd", type=int, default=3, help="disturbances, default 3")
    parser.add_argument("--past-window", type=int, default=32, help="P, default 32")
    parser.add_argument("--horizon", type=int, default=32, help="N, default 32")
    parser.add_argument("--clients", type=int, default=8, help="concurrent connections, default 8")
    parser.add_argument("--batch", type=int, default=64, help="requests per batch call, default 64")
    parser.add_argument("--seconds", type=float, default=4.0, help="seconds per endpoint and round, default 4")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds, default 3")
    parser.add_argument("--http", default="auto", choices=["auto", "h11", "httptools"],
                        help="uvicorn's HTTP implementation (auto: httptools when installed)")
    parser.add_argument("--policy", choices=["exported", "synthetic"], default="exported",
                        help="exported: the served law (observer + DPCPolicy) via training.export (default, imports "
                             "torch in this process only); synthetic: the onnx.helper MLP of "
                             "tests/fixtures/onnx_models.py")
    parser.add_argument("--baseline", type=Path, default=None,
                        help="a second work tree (e.g. `git worktree add --detach /tmp/base <commit>`): its server, "
                             "started from its own copy of this script, is measured in the same rounds, alternating")
    parser.add_argument("--serve", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve is not None:
        serve(args.serve, args.port, args.http)
        return 0
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
