"""`gammapilot router`: a Zenoh router opened by zenoh-python itself (mode "router"), so a
deployment over several machines needs nothing but pip (no zenohd binary ships on PyPI).

Replicas (`gammapilot serve --mode client --connect <router>`), harnesses, metrics clients and
other routers connect to it; it routes queries, publications and liveliness between them.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence

import zenoh

from service.server import ServiceStartError, _first_line, zenoh_config

log = logging.getLogger("gammapilot.router")
DEFAULT_ROUTER_LISTEN = ("tcp/127.0.0.1:7447",)


class ZenohRouter:
    """One Zenoh router session; `start()` / `stop()` or `with`."""

    def __init__(
        self,
        listen: Sequence[str] = DEFAULT_ROUTER_LISTEN,
        connect: Sequence[str] = (),
        multicast_scouting: bool = False,
    ) -> None:
        if not listen:
            raise ValueError("a router needs at least one --listen endpoint")
        self.listen = tuple(listen)
        self.connect = tuple(connect)
        self.multicast_scouting = bool(multicast_scouting)
        self._session: zenoh.Session | None = None

    def start(self) -> ZenohRouter:
        conf = zenoh_config("router", self.listen, self.connect, self.multicast_scouting)
        try:
            self._session = zenoh.open(conf)
        except zenoh.ZError as e:
            raise ServiceStartError(
                f"cannot open the router (listen {list(self.listen)}): {_first_line(e)}"
            ) from None
        log.info("router started", extra={"zid": str(self._session.info.zid()),
                                          "listen": list(self.listen),
                                          "connect": list(self.connect)})
        return self

    @property
    def zid(self) -> str:
        return "" if self._session is None else str(self._session.info.zid())

    def stop(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None
            log.info("router stopped")

    def __enter__(self) -> ZenohRouter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def run_router(router: ZenohRouter, stop: threading.Event) -> None:
    """Start the router, wait for `stop`, close it."""
    with router:
        while not stop.wait(0.5):  # a timed wait keeps the main thread responsive to signals
            pass
