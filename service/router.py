"""`gammapilot router`: a Zenoh router opened by zenoh-python itself (mode "router").

A deployment over several machines so needs nothing but pip (no zenohd binary ships on PyPI).

Replicas (`gammapilot serve --mode client --connect <router>`), harnesses, metrics clients and
other routers connect to it; it routes queries, publications and liveliness between them.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence

import zenoh

from gammapilot.common.zenoh_config import ZenohSettings
from gammapilot.service.errors import ServiceStartError
from gammapilot.service.errors import first_line as _first_line

log = logging.getLogger("gammapilot.router")
DEFAULT_ROUTER_LISTEN = ("tcp/127.0.0.1:7447",)


class ZenohRouter:
    """One Zenoh router session; `start()` / `stop()` or `with`."""

    def __init__(
        self,
        listen: Sequence[str] | None = DEFAULT_ROUTER_LISTEN,
        connect: Sequence[str] | None = (),
        multicast_scouting: bool = False,
        settings: ZenohSettings | None = None,
    ) -> None:
        """Set up the router's settings; the mode is always router.

        `settings` (--zenoh-config, TLS, and endpoints where given) replace listen, connect and
        multicast_scouting.
        """
        if settings is None:
            settings = ZenohSettings(listen=None if listen is None else tuple(listen),
                                     connect=None if connect is None else tuple(connect),
                                     multicast_scouting=bool(multicast_scouting))
        self.settings = settings.replace(mode="router", retry_max_ms=1000)
        self.listen, self.connect = (tuple(e) for e in self.settings.endpoints(
            DEFAULT_ROUTER_LISTEN, ()))
        if not self.listen:
            raise ValueError("a router needs at least one --listen endpoint")
        self._session: zenoh.Session | None = None

    def start(self) -> ZenohRouter:
        """Open the router session; raise ServiceStartError when it cannot be opened."""
        conf = self.settings.build("router", DEFAULT_ROUTER_LISTEN, ())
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
        """The router's Zenoh id."""
        return "" if self._session is None else str(self._session.info.zid())

    def stop(self) -> None:
        """Close the router session."""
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
