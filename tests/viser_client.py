"""A browser-free viewer client: speaks viser's websocket protocol through the /viewer relay.

It does what a browser tab does on the wire: connects with viser's subprotocol, sends a
``ViewerCameraMessage`` (viser registers a client, and the explorer opens its session, on the
first camera message), drains every frame the server pushes (so backpressure is real), and
"clicks" GUI buttons with ``GuiUpdateMessage(uuid, {"value": True})``. It uses viser's
message classes (private API, pinned viser==1.1.1): keep its users few (load and fault tests).
No tests live here.
"""

from __future__ import annotations

import asyncio
import time

import msgspec
import viser
import websockets
from viser import _messages as vm


def _encode(msg) -> bytes:
    return msgspec.msgpack.encode(msg.as_serializable_dict())


class ViewerClient:
    def __init__(self, base_url: str, path: str = "/viewer"):
        self.url = base_url.replace("http://", "ws://") + path
        self.ws = None
        self.frames = 0
        self.bytes = 0
        self._drain: asyncio.Task | None = None

    async def __aenter__(self) -> "ViewerClient":
        self.ws = await websockets.connect(self.url, subprotocols=[f"viser-v{viser.__version__}"],
                                           max_size=None, open_timeout=30)
        self._drain = asyncio.create_task(self._drain_loop())
        await self.ws.send(_encode(vm.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 3.0), fov=1.0, near=0.01, far=100.0,
            image_height=600, image_width=800, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0))))
        return self

    async def _drain_loop(self) -> None:
        try:
            async for m in self.ws:
                self.frames += 1
                self.bytes += len(m)
        except websockets.exceptions.WebSocketException:
            pass

    async def click(self, uuid: str) -> None:
        await self.ws.send(_encode(vm.GuiUpdateMessage(uuid, {"value": True})))

    async def close(self) -> None:
        if self.ws is not None:
            await self.ws.close()
        if self._drain is not None:
            self._drain.cancel()
            await asyncio.gather(self._drain, return_exceptions=True)

    async def abort(self) -> None:
        """Drop the TCP connection without a close handshake (a tab killed, a network cut)."""
        self.ws.transport.abort()
        if self._drain is not None:
            self._drain.cancel()
            await asyncio.gather(self._drain, return_exceptions=True)

    async def __aexit__(self, *exc) -> None:
        await self.close()


async def wait_for(pred, timeout: float = 60.0, every: float = 0.05):
    """Poll ``pred()`` on the event loop until it is truthy; its value, or None on time-out."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        await asyncio.sleep(every)
    return None
