#!/usr/bin/env python3
"""TEST: openpi-client's own `WebsocketClientPolicy` against tools/serve.

    python tests/servers/check_openpi_client.py TORCHSCRIPT_PORT PYTHON_PORT MODEL.pt

TORCHSCRIPT_PORT serves MODEL.pt with `--batch-max 4`; PYTHON_PORT serves
tools/serve/examples/openpi_libero.py:make. Checks the metadata frame, that
answers equal the model run directly, the batch extension, /healthz, and that a
bad request comes back as openpi's client reports server errors.
"""
import json
import os
import sys
import urllib.request

import numpy as np
import torch
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.sync.client import connect

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "tools", "serve"))
import serve  # noqa: E402


def main():
    ts_port, py_port, model = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    rng = np.random.default_rng(0)
    contract = json.load(open(os.path.splitext(model)[0] + ".json"))
    state_dim = sum(s["dim"] for s in contract["state"])

    def observation():
        obs = {"observation/state": rng.normal(size=state_dim).astype(np.float32), "prompt": "pick up the cube"}
        for c in contract["cameras"]:
            obs[f"observation/images/{c['name']}"] = rng.integers(0, 256, (c["height"], c["width"], 3), dtype=np.uint8)
        return obs

    # The same model run directly, as the torchscript plugin does.
    module = torch.jit.load(model).eval()
    offset, scale = serve.affine(contract["action_normalization"], contract["action_dim"])

    def expected(batch):
        images = [torch.from_numpy(np.stack([o[f"observation/images/{c['name']}"] for o in batch])).permute(0, 3, 1, 2).contiguous()
                  for c in contract["cameras"]]
        state = torch.from_numpy(np.stack([o["observation/state"] for o in batch]))
        with torch.no_grad():
            out = module.forward(images, state, [o["prompt"] for o in batch]).numpy()
        return (out.astype(np.float64) * scale + offset).astype(np.float32)

    client = WebsocketClientPolicy(f"ws://127.0.0.1:{ts_port}")
    metadata = client.get_server_metadata()
    assert metadata["vlaps_batch"] == {"max": 4}, metadata
    assert metadata["chunk_len"] == contract["chunk_len"], metadata
    obs = observation()
    answer = client.infer(obs)
    assert answer["actions"].shape == (contract["chunk_len"], contract["action_dim"]), answer["actions"].shape
    assert np.array_equal(answer["actions"], expected([obs])[0])
    assert "server_timing" in answer and "policy_timing" in answer

    # The batch extension, with openpi-client's codec.
    batch = [observation() for _ in range(3)]
    request = {k: np.stack([o[k] for o in batch]) for k in batch[0] if k != "prompt"}
    request["prompt"] = [o["prompt"] for o in batch]
    request["vlaps_batch"] = 3
    with connect(f"ws://127.0.0.1:{ts_port}", compression=None, max_size=None) as ws:
        msgpack_numpy.unpackb(ws.recv())
        ws.send(msgpack_numpy.packb(request))
        batched = msgpack_numpy.unpackb(ws.recv())["actions"]
    assert batched.shape == (3, contract["chunk_len"], contract["action_dim"]), batched.shape
    assert np.array_equal(batched, expected(batch))

    # A server error reaches openpi's client as it reports them: a RuntimeError with the traceback.
    try:
        client.infer({"observation/state": np.zeros(3, np.float32), "prompt": "x"})
        raise AssertionError("a malformed request was answered")
    except RuntimeError as e:
        assert "Error in inference server" in str(e) and "Traceback" in str(e), e

    with urllib.request.urlopen(f"http://127.0.0.1:{ts_port}/healthz") as response:
        assert response.status == 200 and response.read() == b"OK\n"

    # A Python model behind openpi's LIBERO layout: (horizon, 7) actions per observation.
    libero = WebsocketClientPolicy(f"ws://127.0.0.1:{py_port}")
    assert "vlaps_batch" not in libero.get_server_metadata()
    obs = {"observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
           "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
           "observation/state": rng.normal(size=8), "prompt": "put the bowl on the plate"}
    actions = libero.infer(obs)["actions"]
    assert actions.shape == (10, 7) and np.all(np.isfinite(actions)), actions.shape
    print("openpi-client and tools/serve agree")


if __name__ == "__main__":
    main()
