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
itself with one model after traffic.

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

TARGET_RATIO = 0.5
TARGET_P99_MS = 15.0
TARGET_BATCH_PER_S = 20_000.0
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


def measure_rss(model_dir: Path, body: bytes) -> tuple[float, float]:
    """VmRSS and VmHWM (MB) of ``python -m service`` with the models of ``model_dir``, after 200 requests."""
    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "service", "--model-dir", str(model_dir), "--port", str(port),
                                "--workers", "1"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_ready(f"http://127.0.0.1:{port}/readyz", process, timeout_s=60.0)
        asyncio.run(load(port, _request("/v1/control", body), clients=4, seconds=1.0))
        return _rss_mb(process.pid)
    finally:
        stop_service(process)


def run(args: argparse.Namespace) -> int:
    import orjson

    from tests.fixtures.onnx_models import binary_infer_body, random_request, write_policy_onnx

    dims = {"ny": args.ny, "nu": args.nu, "nd": args.nd, "past_window": args.past_window, "horizon": args.horizon}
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
        port = free_port()
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        server = subprocess.Popen([sys.executable, __file__, "--serve", str(model_dir), "--port", str(port),
                                   "--http", args.http],
                                  cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            wait_ready(f"http://127.0.0.1:{port}/readyz", server, timeout_s=60.0)
            binary, binary_headers = binary_infer_body(batch_bodies)
            requests = {"control": _request("/v1/control", body), "constant": _request("/bench/constant", body),
                        "batch": _request("/v1/control/batch", batch),
                        "binary": _request("/v2/models/policy/infer", binary, binary_headers)}
            asyncio.run(load(port, requests["control"], clients=args.clients, seconds=1.0))  # warm-up
            results: dict[str, list[list[float]]] = {name: [] for name in requests}
            server_cpu: dict[str, float] = dict.fromkeys(requests, 0.0)
            for _ in range(args.rounds):
                for name, request in requests.items():
                    before = _cpu_seconds(server.pid)
                    results[name].append(asyncio.run(load(port, request, clients=args.clients,
                                                          seconds=args.seconds)))
                    server_cpu[name] += _cpu_seconds(server.pid) - before
        finally:
            stop_service(server)
        rss, hwm = measure_rss(model_dir, body)

    def rate(name: str) -> float:
        return statistics.median(len(r) / args.seconds for r in results[name])

    def pct(name: str, q: float) -> float:
        merged = sorted(x for r in results[name] for x in r)
        return merged[min(len(merged) - 1, int(q * len(merged)))] * 1e3

    def cpu_ms(name: str) -> float:
        """The server's CPU time per answered request, ms."""
        return server_cpu[name] / max(1, sum(len(r) for r in results[name])) * 1e3

    ratio = rate("control") / rate("constant")
    batch_per_s = rate("batch") * args.batch
    binary_per_s = rate("binary") * args.batch
    print(f"service HTTP benchmark ({args.policy} policy): uvicorn 1 worker (http={args.http}), "
          f"{args.clients} concurrent keep-alive clients, "
          f"{args.rounds} rounds x {args.seconds:g} s per endpoint; ny={args.ny} nu={args.nu} nd={args.nd} "
          f"P={args.past_window} N={args.horizon}; body {len(body)} B, batch body {len(batch)} B")
    for name, label in (("control", "POST /v1/control"), ("constant", "POST /bench/constant (reads body)"),
                        ("batch", f"POST /v1/control/batch x{args.batch}"),
                        ("binary", f"POST /v2/.../infer binary, B={args.batch}")):
        print(f"  {label:<36} {rate(name):8.0f} req/s   p50 {pct(name, 0.5):6.2f} ms   p99 {pct(name, 0.99):6.2f} ms"
              f"   server CPU {cpu_ms(name):6.3f} ms/request")
    print(f"  control / constant throughput          {ratio:8.2f}     target >= {TARGET_RATIO:.2f}  "
          f"{'OK' if ratio >= TARGET_RATIO else 'MISSED'}")
    print(f"  control p99                            {pct('control', 0.99):8.2f} ms  target <= {TARGET_P99_MS:.0f} ms  "
          f"{'OK' if pct('control', 0.99) <= TARGET_P99_MS else 'MISSED'}")
    print(f"  batch route                            {batch_per_s:8.0f} trajectories/s  target >= "
          f"{TARGET_BATCH_PER_S:,.0f}  {'OK' if batch_per_s >= TARGET_BATCH_PER_S else 'MISSED'}")
    print(f"  batch route per server CPU-second      {args.batch / (cpu_ms('batch') * 1e-3):8.0f} trajectories "
          "(capacity of one worker's core, the load generator's share of the 2 cores excluded)")
    print(f"  v2 infer, binary tensors               {binary_per_s:8.0f} trajectories/s")
    print(f"  python -m service, 1 worker, 1 model   VmRSS {rss:6.1f} MB, peak VmHWM {hwm:6.1f} MB  target <= "
          f"{TARGET_RSS_MB:.0f} MB  {'OK' if hwm <= TARGET_RSS_MB else 'MISSED'}")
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
    parser.add_argument("--serve", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve is not None:
        serve(args.serve, args.port, args.http)
        return 0
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
