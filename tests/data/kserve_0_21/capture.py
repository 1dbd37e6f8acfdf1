"""Capture the requests kserve's ``InferenceRESTClient.infer`` sends, into the files beside this script.

kserve pins pandas < 3, protobuf < 7 and python-dateutil < 3, so it runs in a virtualenv of its own:

    python3 -m venv /tmp/kserve-venv && /tmp/kserve-venv/bin/pip install kserve==0.21.0
    /tmp/kserve-venv/bin/python tests/data/kserve_0_21/capture.py

The request is the probe request of the tests' small policy (ny=3, nu=2, nd=2, P=6, N=10, inputs in [0, 1]),
id "kserve-1", sent once with JSON tensors and once with binary tensors; a mock transport takes it instead of a
server. ``infer_<kind>.body`` holds the bytes, ``infer_<kind>.json`` the method, path and the headers that
matter (content type, Inference-Header-Content-Length). tests/test_service_oip_clients.py replays them.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import httpx
import numpy as np
from kserve import InferenceRESTClient, InferInput, InferRequest, RESTConfig

HERE = Path(__file__).parent
NY, NU, ND, P, N = 3, 2, 2, 6, 10
ARRAYS = {
    "past_outputs": np.full((1, P, NY), 21.0, np.float32),
    "output_lower": np.full((1, N, NY), 20.0, np.float32),
    "output_upper": np.full((1, N, NY), 23.0, np.float32),
    "input_lower": np.zeros((1, N, NU), np.float32),
    "input_upper": np.ones((1, N, NU), np.float32),
    "disturbance_forecast": np.zeros((1, N, ND), np.float32),
}
KEPT_HEADERS = ("content-type", "inference-header-content-length")


async def capture(binary: bool) -> httpx.Request:
    sent: list[httpx.Request] = []

    def take(request: httpx.Request) -> httpx.Response:
        sent.append(request)
        return httpx.Response(500, json={"error": "captured"})

    client = InferenceRESTClient(RESTConfig(protocol="v2", retries=0, transport=httpx.MockTransport(take)))
    inputs = []
    for name, array in ARRAYS.items():
        tensor = InferInput(name, list(array.shape), "FP32")
        tensor.set_data_from_numpy(array, binary_data=binary)
        inputs.append(tensor)
    try:
        await client.infer("http://127.0.0.1:1", InferRequest(model_name="policy", infer_inputs=inputs,
                                                              request_id="kserve-1"), model_name="policy")
    except httpx.HTTPStatusError:  # the mock's 500: the request is what counts
        pass
    finally:
        await client.close()
    return sent[0]


def main() -> None:
    for kind, binary in (("json", False), ("binary", True)):
        request = asyncio.run(capture(binary))
        (HERE / f"infer_{kind}.body").write_bytes(request.content)
        headers = {key: value for key, value in request.headers.items() if key in KEPT_HEADERS}
        record = {"sdk": "kserve 0.21.0", "method": request.method, "path": request.url.path, "headers": headers}
        (HERE / f"infer_{kind}.json").write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main()
