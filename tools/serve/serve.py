#!/usr/bin/env python3
"""A policy server on openpi's websocket protocol, for any Python model.

    .deps/torch-venv/bin/python tools/serve/serve.py --torchscript configs/libero/policy/step_1200/policy.pt
    .deps/torch-venv/bin/python tools/serve/serve.py --policy tools/serve/examples/openpi_libero.py:make --batch-max 32

The wire format is openpi-client's own (`openpi_client.msgpack_numpy`) and the
framing is that of openpi's `serving/websocket_policy_server.py`: a metadata
frame on connect, then one response per request; a server-side error is sent
as a text frame (the traceback) and the connection is closed with code 1011.
`GET /healthz` answers 200 "OK". Each connection is served on its own thread,
so several clients (or the `remote` plugin's `connections`) run concurrently
wherever the model releases the GIL, as PyTorch does.

Policies:
- `--torchscript policy.pt`: a model with a `policy.json` contract (see
  docs/training.md). A request carries `observation/state` (float32, the
  contract's state vectors concatenated), `observation/images/<camera>`
  (uint8 HxWx3) for each contract camera, and `prompt` (`--state-key`,
  `--image-key CAMERA=KEY` and `--prompt-key` rename them); the response's
  `actions` are in the world's action space (the contract's normalization undone).
- `--policy module:factory` (a module name or a .py path): `factory(**args)`
  returns an object with `infer(obs: dict) -> {"actions": ndarray}`, openpi's
  policy interface; `--arg key=value` passes arguments.

The batch extension (docs/serving.md): with `--batch-max N` the metadata holds
`"vlaps_batch": {"max": N}`; a client may then send arrays with a leading batch
dimension, a list of prompts and `"vlaps_batch": B`, and gets actions of shape (B, T, A). Such a
request goes to the policy's `infer_batch(obs)` if it has one, else to `infer`
once per observation.
"""
import argparse
import http
import importlib
import importlib.util
import json
import logging
import os
import sys
import time
import traceback

import numpy as np
from openpi_client import msgpack_numpy
from websockets.sync.server import serve

log = logging.getLogger("vlaps-serve")


class TorchScriptPolicy:
    """A vlaps TorchScript policy behind openpi's policy interface."""

    def __init__(self, model: str, threads: int = 1, image_keys: dict | None = None, state_key: str = "observation/state",
                 prompt_key: str = "prompt"):
        import torch

        self.torch = torch
        torch.set_num_threads(threads)
        with open(os.path.splitext(model)[0] + ".json") as f:
            self.contract = json.load(f)
        if self.contract.get("format") != "vlaps-torchscript-v1":
            raise ValueError(f"{model}: the contract's format is {self.contract.get('format')!r}, expected 'vlaps-torchscript-v1'")
        self.module = torch.jit.load(model).eval()
        self.state_dim = sum(s["dim"] for s in self.contract["state"])
        self.affine = affine(self.contract.get("action_normalization"), self.contract["action_dim"])
        cameras = [c["name"] for c in self.contract["cameras"]]
        self.image_keys = {c: f"observation/images/{c}" for c in cameras}
        for camera, key in (image_keys or {}).items():
            if camera not in self.image_keys:
                raise ValueError(f"--image-key {camera}={key}: the contract has no camera {camera!r} (it has {cameras})")
            self.image_keys[camera] = key
        self.state_key, self.prompt_key = state_key, prompt_key

    def metadata(self) -> dict:
        c = self.contract
        return {"vlaps_inputs": {"state": [s["name"] for s in c["state"]], "images": [x["name"] for x in c["cameras"]]},
                "chunk_len": c["chunk_len"], "action_dim": c["action_dim"]}

    def infer(self, obs: dict) -> dict:
        batched = {k: (v[None] if isinstance(v, np.ndarray) else [v]) for k, v in obs.items()}
        return {"actions": self.infer_batch(batched)["actions"][0]}

    def infer_batch(self, obs: dict) -> dict:
        torch = self.torch
        state = np.asarray(obs[self.state_key], dtype=np.float32)
        if state.ndim != 2 or state.shape[1] != self.state_dim:
            raise ValueError(f"{self.state_key} has shape {state.shape}, the contract needs (B, {self.state_dim})")
        images = []
        for camera in self.contract["cameras"]:
            key = self.image_keys[camera["name"]]
            image = np.asarray(obs[key], dtype=np.uint8)
            if image.shape[1:] != (camera["height"], camera["width"], 3):
                raise ValueError(f"{key} has shape {image.shape}, the contract needs (B, {camera['height']}, {camera['width']}, 3)")
            images.append(torch.from_numpy(np.ascontiguousarray(image)).permute(0, 3, 1, 2).contiguous())
        prompts = obs.get(self.prompt_key, [""] * len(state))
        prompts = [prompts] * len(state) if isinstance(prompts, str) else list(prompts)
        # As the torchscript plugin calls it: the graph executor unoptimized (its
        # optimizations depend on earlier calls' shapes and may round differently on some
        # CPUs), the state in torch's own aligned memory (msgpack leaves arrays wherever
        # the frame put them, and MKL's kernels may round differently for other alignments).
        with torch.no_grad(), torch.jit.optimized_execution(False):
            out = self.module.forward(images, torch.tensor(state), prompts)
        if isinstance(out, dict):
            out = out["actions"]
        actions = out.to(torch.float32).numpy()
        if self.affine is not None:
            offset, scale = self.affine
            # As the torchscript plugin maps them back: in float64, per dimension, then float32.
            actions = (actions.astype(np.float64) * scale + offset).astype(np.float32)
        return {"actions": actions}


def affine(normalization, action_dim):
    """(offset, scale) with normalized = (x - offset) / scale, as vlaps_search::Normalization."""
    if normalization is None or normalization["scheme"] == "identity":
        return None
    if normalization["scheme"] == "bounds":
        low, high = np.asarray(normalization["low"], np.float64), np.asarray(normalization["high"], np.float64)
        return (high + low) / 2.0, np.maximum((high - low) / 2.0, 1e-12)
    if normalization["scheme"] == "z_score":
        return np.asarray(normalization["mean"], np.float64), np.maximum(np.asarray(normalization["std"], np.float64), 1e-12)
    raise ValueError(f"unknown action_normalization scheme {normalization['scheme']!r}")


def load_factory(spec: str):
    """`package.module:factory` or `path/to/file.py:factory`."""
    target, _, name = spec.rpartition(":")
    if not target or not name:
        raise SystemExit(f"--policy {spec!r}: expected module:factory")
    if target.endswith(".py"):
        module_spec = importlib.util.spec_from_file_location(os.path.splitext(os.path.basename(target))[0], target)
        if module_spec is None:
            raise SystemExit(f"--policy {spec!r}: cannot load {target}")
        module = importlib.util.module_from_spec(module_spec)
        module_spec.loader.exec_module(module)
    else:
        module = importlib.import_module(target)
    factory = getattr(module, name, None)
    if factory is None:
        raise SystemExit(f"--policy {spec!r}: {target} has no {name!r}")
    return factory


def batch_size(obs: dict) -> int:
    for value in obs.values():
        if isinstance(value, np.ndarray):
            return value.shape[0]
        if isinstance(value, list):
            return len(value)
    raise ValueError("a batched request without arrays or lists")


def infer(policy, obs: dict, batched: bool) -> dict:
    if not batched:
        return policy.infer(obs)
    if hasattr(policy, "infer_batch"):
        return policy.infer_batch(obs)
    n = batch_size(obs)
    singles = [policy.infer({k: v[i] for k, v in obs.items()}) for i in range(n)]
    return {"actions": np.stack([np.asarray(s["actions"]) for s in singles])}


class Server:
    def __init__(self, policy, metadata: dict, batch_max: int | None):
        self.policy = policy
        self.metadata = dict(metadata)
        if batch_max:
            self.metadata["vlaps_batch"] = {"max": batch_max}
        self.batch_max = batch_max

    def handle(self, connection):
        packer = msgpack_numpy.Packer()
        connection.send(packer.pack(self.metadata))
        while True:
            try:
                message = connection.recv()
            except Exception:  # the client went away
                return
            try:
                start = time.monotonic()
                obs = msgpack_numpy.unpackb(message)
                batch = obs.pop("vlaps_batch", None)
                if batch is not None and (self.batch_max is None or batch > self.batch_max):
                    raise ValueError(f"a batch of {batch} observations, this server takes at most {self.batch_max}")
                batched = batch is not None
                result = infer(self.policy, obs, batched)
                infer_ms = 1000 * (time.monotonic() - start)
                result = dict(result, policy_timing={"infer_ms": infer_ms}, server_timing={"infer_ms": infer_ms})
                connection.send(packer.pack(result))
            except Exception:
                connection.send(traceback.format_exc())
                connection.close(code=1011, reason="Internal server error. Traceback included in previous frame.")
                return


def health_check(connection, request):
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--torchscript", help="a TorchScript policy with its policy.json contract")
    which.add_argument("--policy", help="module:factory (or file.py:factory) returning an object with infer(obs)")
    parser.add_argument("--arg", action="append", default=[], help="key=value for the factory (values parsed as JSON if they can be)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000, help="0 picks a free port (printed)")
    parser.add_argument("--batch-max", type=int, default=None, help="advertise the batch extension with this maximum")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (TorchScript policies)")
    parser.add_argument("--image-key", action="append", default=[], metavar="CAMERA=KEY",
                        help="TorchScript policies: the request key of a contract camera (default observation/images/CAMERA)")
    parser.add_argument("--state-key", default="observation/state", help="TorchScript policies: the request key of the state")
    parser.add_argument("--prompt-key", default="prompt", help="TorchScript policies: the request key of the instruction")
    parser.add_argument("--port-file", help="write the bound port here once listening")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")

    if args.torchscript:
        image_keys = dict(item.split("=", 1) for item in args.image_key)
        policy = TorchScriptPolicy(args.torchscript, threads=args.threads, image_keys=image_keys, state_key=args.state_key,
                                   prompt_key=args.prompt_key)
        metadata = policy.metadata()
    else:
        kwargs = {}
        for item in args.arg:
            key, _, value = item.partition("=")
            try:
                kwargs[key] = json.loads(value)
            except json.JSONDecodeError:
                kwargs[key] = value
        policy = load_factory(args.policy)(**kwargs)
        metadata = policy.metadata() if hasattr(policy, "metadata") else {}
    server = Server(policy, metadata, args.batch_max)
    with serve(server.handle, args.host, args.port, compression=None, max_size=None, process_request=health_check) as ws:
        port = ws.socket.getsockname()[1]
        log.info("serving on ws://%s:%d (healthz: http://%s:%d/healthz)", args.host, port, args.host, port)
        if args.port_file:
            with open(args.port_file + ".tmp", "w") as f:
                f.write(str(port))
            os.replace(args.port_file + ".tmp", args.port_file)
        print(port, flush=True)
        ws.serve_forever()


if __name__ == "__main__":
    sys.exit(main())
