#!/usr/bin/env python3
"""TEST FIXTURE: a minimal policy server built on openpi-client's
`msgpack_numpy` with the framing of openpi's `serving/websocket_policy_server.py`
(asyncio websockets, compression off, no size limit, metadata frame first, a
traceback as a text frame then close 1011, /healthz), serving the toy world's
noise-free goal-seeking policy, which can misbehave on purpose after some requests.

    python tests/servers/openpi_minimal.py --port-file F [--mode M --after N] [--record DIR] [--tls CERT KEY]

With `--tls`, it serves wss:// with that PEM certificate and key.

Its policy is toy-vla's with noise 0, in float32 as toy-vla computes it: a chunk
of `--chunk-len` unit steps from `agent_pos` toward `goal_pos`. Modes, from
request N+1 on: `hang` (never answers), `traceback` (a server error),
`wrong-shape` (actions of shape (T, 1)), `nan`, `no-actions`, `exit` (the
process ends, so reconnections are refused).
"""
import argparse
import asyncio
import http
import os
import ssl
import sys
import traceback

import msgpack
import numpy as np
import websockets.asyncio.server as ws_server
from openpi_client import msgpack_numpy


def toy_policy(obs, chunk_len):
    position = np.asarray(obs["agent_pos"], np.float32)
    goal = np.asarray(obs["goal_pos"], np.float32)
    to_goal = goal - position
    norm = np.maximum(np.sqrt(to_goal[0] * to_goal[0] + to_goal[1] * to_goal[1]), np.float32(1e-6))
    step = np.clip((to_goal / norm).astype(np.float64), -1.0, 1.0).astype(np.float32)
    return np.tile(step, (chunk_len, 1))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--port-file", required=True)
    parser.add_argument("--mode", default="good")
    parser.add_argument("--after", type=int, default=0)
    parser.add_argument("--chunk-len", type=int, default=4)
    parser.add_argument("--record", help="save every request's arrays here as .npy files")
    parser.add_argument("--tls", nargs=2, metavar=("CERT", "KEY"), help="serve wss:// with this certificate")
    args = parser.parse_args()
    served = 0

    async def handler(websocket):
        nonlocal served
        packer = msgpack_numpy.Packer()
        if args.mode == "slow-handshake":
            # Connected, but the metadata frame that completes the handshake never comes.
            await asyncio.sleep(3600)
        await websocket.send(packer.pack([1, 2] if args.mode == "list-metadata" else {}))
        while True:
            try:
                obs = msgpack_numpy.unpackb(await websocket.recv())
                served += 1
                if args.record:
                    os.makedirs(args.record, exist_ok=True)
                    for key, value in obs.items():
                        if isinstance(value, np.ndarray):
                            np.save(os.path.join(args.record, f"{served}-{key.replace('/', '_')}.npy"), value)
                misbehave = args.mode if served > args.after else "good"
                if misbehave == "exit":
                    os._exit(0)
                if misbehave == "ping":
                    # Alive but never answering: a ping every 0.2 s.
                    while True:
                        await websocket.ping()
                        await asyncio.sleep(0.2)
                if misbehave == "hang":
                    await asyncio.sleep(3600)
                if misbehave == "huge-frame":
                    # A frame header that claims 2^62 bytes, and nothing after it.
                    websocket.transport.write(b"\x82\x7f" + (1 << 62).to_bytes(8, "big"))
                    await asyncio.sleep(3600)
                if misbehave == "huge-traceback":
                    raise RuntimeError("\x1b[31m" + "x" * (10 << 20) + "\x1b[0m the end")
                if misbehave == "traceback":
                    raise RuntimeError("injected failure in the policy")
                if misbehave in ("huge-shape", "wrapping-shape"):
                    # Shapes whose product overflows: [4, 2^62 + 2] (huge), and
                    # [2^62 + 4, 2], whose product wraps around to 32 bytes (the data's size).
                    shape = [4, (1 << 62) + 2] if misbehave == "huge-shape" else [(1 << 62) + 4, 2]
                    array = {b"__ndarray__": True, b"data": bytes(32), b"dtype": "<f4", b"shape": shape}
                    await websocket.send(msgpack.packb({"actions": array}))
                    continue
                actions = toy_policy(obs, args.chunk_len)
                if misbehave == "wrong-shape":
                    actions = actions[:, :1]
                if misbehave == "nan":
                    actions[0, 0] = np.nan
                response = {"actions": actions, "server_timing": {"infer_ms": 0.0}}
                if misbehave == "no-actions":
                    response = {"action": actions}
                if misbehave == "drip":
                    # A whole valid frame, one byte every 0.2 s.
                    frame = packer.pack(response)
                    header = b"\x82" + (bytes([len(frame)]) if len(frame) < 126 else b"\x7e" + len(frame).to_bytes(2, "big"))
                    for byte in header + frame:
                        websocket.transport.write(bytes([byte]))
                        await asyncio.sleep(0.2)
                    continue
                await websocket.send(packer.pack(response))
            except websockets_closed():
                break
            except Exception:
                await websocket.send(traceback.format_exc())
                await websocket.close(code=1011, reason="Internal server error. Traceback included in previous frame.")
                raise

    def health_check(connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    tls = None
    if args.tls:
        tls = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        tls.load_cert_chain(*args.tls)

    async def serve():
        async with ws_server.serve(handler, "127.0.0.1", 0, compression=None, max_size=None,
                                   process_request=health_check, ssl=tls) as server:
            port = server.sockets[0].getsockname()[1]
            with open(args.port_file + ".tmp", "w") as f:
                f.write(str(port))
            os.replace(args.port_file + ".tmp", args.port_file)
            await server.serve_forever()

    asyncio.run(serve())


def websockets_closed():
    import websockets

    return websockets.ConnectionClosed


if __name__ == "__main__":
    sys.exit(main())
