"""A Zenoh router for a testbed of several cars (``python -m protocol router``).

Cars (``firmware-sim``), cameras and ground stations that are not on one machine meet through
a router: each opens its session as a client (``zenoh://PREFIX?mode=client&connect=tcp/
HOST:PORT``) and the router routes the samples and liveliness tokens between them. Each car
has its own key prefix, ``testbed/car/<id>`` (``.../up``, ``.../down``, ``.../alive/<role>``,
``.../camera``; docs/protocol.md, "Several cars"), so one router carries every car's link.

The router listens on the given endpoints only (127.0.0.1 by default), with multicast
scouting off. A client whose router goes away keeps retrying to connect and its links come
back when a router listens there again.
"""

from __future__ import annotations

import json
from typing import Any

import zenoh

from protocol.errors import UsageError

__all__ = ["ZenohRouter", "car_prefix", "router_config"]


def car_prefix(car_id: int, base: str = "testbed/car") -> str:
    """The key prefix of car ``car_id``'s link: ``testbed/car/<id>``."""
    if not 0 <= int(car_id) <= 0xFFFF:
        raise UsageError(f"car id {car_id}: must be 0..65535")
    return f"{base.strip('/')}/{int(car_id)}"


def router_config(listen: list[str]) -> Any:
    """The zenoh.Config of the router: mode router, ``listen`` endpoints, no scouting."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    return conf


class ZenohRouter:
    """A router session in this process (``close`` ends it)."""

    def __init__(self, listen: list[str] | str = "tcp/127.0.0.1:7447") -> None:
        self.listen = [listen] if isinstance(listen, str) else list(listen)
        if not self.listen:
            raise UsageError("router: give at least one endpoint to listen on")
        try:
            self._session = zenoh.open(router_config(self.listen))
        except zenoh.ZError as e:
            raise UsageError(f"router {','.join(self.listen)}: cannot open: {e}") from None

    def close(self) -> None:
        self._session.close()

    def __enter__(self) -> ZenohRouter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
