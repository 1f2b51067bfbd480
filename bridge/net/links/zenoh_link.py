"""zenoh link (the default): one publisher and one subscriber per site, a
liveliness token per site, explicit endpoints, no multicast scouting.

Key expressions, for ``namespace`` ``ns`` and ``session_id`` ``s`` (8 hex
digits)::

    hapbridge/<ns>/<s>/m2s          master -> slave frames (master publishes)
    hapbridge/<ns>/<s>/s2m          slave -> master frames (slave publishes)
    hapbridge/<ns>/<s>/hello/<role> HELLO and BYE of each site; every site hears every other
    hapbridge/<ns>/<s>/alive/<role> liveliness token of each site

HELLO and BYE go to the ``hello`` key (the link reads the frame's type byte),
whether or not a peer is present, and every site subscribes to all of them
(not its own): two sites of the same role (two masters) hear each other there
and refuse each other by name, where the sample keys would keep them apart
without a word. Samples, pings and pongs go to ``m2s`` / ``s2m``.

Diagnosis (:meth:`ZenohLink.diagnosis`): the zenoh links this session has (its
peers' addresses), whether the peer's token is alive, and the liveliness tokens
of hapbridge sites of *other* namespaces or sessions that this session can see
(``hapbridge/*/*/alive/*``): two sites with different ``session`` values never
hear each other's frames, so that is how a site says "a master site of
session 3001 is on this network; this site is in session 3000".

The publisher uses priority REAL_TIME, express (no batching) and congestion
control DROP, so ``send`` never blocks. ``connected()`` is True while the peer
site's liveliness token is alive: it appears when the peer's session joins and
goes away when the peer closes (within milliseconds) or stops answering (after
``lease_ms``; zenoh's default of 10 s is far too long for a haptic loop, so
the default here is 500 ms with 4 keep-alives per lease).

Modes: ``peer`` (the sites talk directly: one ``listen``s, the other
``connect``s; with neither given the master listens on tcp/127.0.0.1:7448 and
the slave connects there) and ``client`` (both connect to a ``hapbridge
router``). A peer whose connect endpoint is unreachable still opens (zenoh
keeps retrying); a client whose router is unreachable fails at once with
LinkError.

TLS: with a ``tls`` table every endpoint must be ``tls/...``; ``root_ca``
(PEM of the CA that signs the peers' certificates), ``cert`` and ``key`` (this
site's certificate chain and private key), ``mutual`` (default true: each side
also demands the other's certificate, i.e. zenoh ``enable_mtls``) and
``verify_name`` (default true: the certificate must name the host/IP dialled)
map onto zenoh's ``transport/link/tls/*`` keys.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time

from hapbridge.bridge.net import protocol
from hapbridge.bridge.net.links.base import Link
from hapbridge.errors import ConfigError, LinkError

_ANNOUNCED = frozenset((int(protocol.MsgType.HELLO), int(protocol.MsgType.BYE)))
"""Frame types published on the session's ``hello`` key."""
SIGHTINGS_KEY = "hapbridge/*/*/alive/*"
"""Every hapbridge site's liveliness token, whatever its namespace and session."""

DEFAULT_PEER_ENDPOINT = "tcp/127.0.0.1:7448"
_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")


def key_prefix(namespace: str, session_id: int) -> str:
    """``hapbridge/<namespace>/<session as 8 hex digits>``."""
    return f"hapbridge/{namespace}/{session_id:08x}"


def _json(v) -> str:
    return json.dumps(v)


def build_config(*, mode: str, listen: list[str], connect: list[str], multicast_scouting: bool = False,
                 lease_ms: int = 500, keep_alive: int = 4, tls: dict | None = None):
    """A ``zenoh.Config`` from validated options (shared with the router command)."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", _json(mode))
    cfg.insert_json5("listen/endpoints", _json(list(listen)))
    cfg.insert_json5("connect/endpoints", _json(list(connect)))
    cfg.insert_json5("scouting/multicast/enabled", _json(bool(multicast_scouting)))
    cfg.insert_json5("scouting/gossip/enabled", _json(bool(multicast_scouting) or mode != "peer"))
    cfg.insert_json5("transport/link/tx/lease", _json(int(lease_ms)))
    cfg.insert_json5("transport/link/tx/keep_alive", _json(int(keep_alive)))
    if tls:
        base = "transport/link/tls/"
        cfg.insert_json5(base + "root_ca_certificate", _json(tls["root_ca"]))
        if tls.get("cert"):
            cfg.insert_json5(base + "listen_certificate", _json(tls["cert"]))
            cfg.insert_json5(base + "listen_private_key", _json(tls["key"]))
            cfg.insert_json5(base + "connect_certificate", _json(tls["cert"]))
            cfg.insert_json5(base + "connect_private_key", _json(tls["key"]))
        cfg.insert_json5(base + "enable_mtls", _json(bool(tls.get("mutual", True))))
        cfg.insert_json5(base + "verify_name_on_connect", _json(bool(tls.get("verify_name", True))))
    return cfg


def check_endpoints(key: str, value, *, tls: bool = False) -> list[str]:
    """Validate a list of zenoh endpoint strings (``proto/address``)."""
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, (list, tuple)) or not all(isinstance(e, str) for e in value):
        raise ConfigError(key, value, "must be a list of zenoh endpoints like 'tcp/127.0.0.1:7447'")
    for e in value:
        if not _ENDPOINT_RE.match(e):
            raise ConfigError(key, e, "is not a zenoh endpoint 'proto/address' (tcp, udp, tls, quic, ws)")
        if tls and not e.startswith("tls/"):
            raise ConfigError(key, e, "with [link.tls] every endpoint must be tls/... (no plain-text fallback)")
    return list(value)


def parse_tls(t) -> dict:
    """Validate a ``tls`` table: files must exist; ``cert`` and ``key`` go together."""
    out = {}
    for name in ("root_ca", "cert", "key"):
        v = t.raw(name, None)
        if v is None:
            continue
        if not isinstance(v, str) or not os.path.isfile(v):
            raise ConfigError(t.key(name), v, "must be the path of an existing PEM file")
        out[name] = v
    if "root_ca" not in out:
        raise ConfigError(t.key("root_ca"), None, "is required with TLS (the CA that signs the sites' certificates)")
    if ("cert" in out) != ("key" in out):
        missing = "key" if "cert" in out else "cert"
        raise ConfigError(t.key(missing), None, "cert and key must be given together")
    out["mutual"] = t.boolean("mutual", True)
    out["verify_name"] = t.boolean("verify_name", True)
    if out["mutual"] and "cert" not in out:
        raise ConfigError(t.key("cert"), None, "is required with mutual = true")
    t.reject_unknown()
    return out


class ZenohLink(Link):
    """A zenoh link end (see module docstring).

    Parameters
    ----------
    role : {"master", "slave"}
    namespace : str
    session_id : int
    mode : {"peer", "client"}
    listen, connect : list of str
        zenoh endpoints.
    multicast_scouting : bool
    lease_ms : int
    keep_alive : int
    tls : dict or None
        Output of :func:`parse_tls`.
    """

    kind = "zenoh"

    def __init__(self, role: str = "master", *, namespace: str = "lab", session_id: int = 0, mode: str = "peer",
                 listen: list[str] = (), connect: list[str] = (), multicast_scouting: bool = False,
                 lease_ms: int = 500, keep_alive: int = 4, tls: dict | None = None) -> None:
        super().__init__(role)
        self.namespace = namespace
        self.session_id = session_id
        self.mode = mode
        self.listen = list(listen)
        self.connect = list(connect)
        self.multicast_scouting = multicast_scouting
        self.lease_ms = lease_ms
        self.keep_alive = keep_alive
        self.tls = tls
        prefix = key_prefix(namespace, session_id)
        peer = "slave" if role == "master" else "master"
        self.tx_key = f"{prefix}/{'m2s' if role == 'master' else 's2m'}"
        self.rx_key = f"{prefix}/{'s2m' if role == 'master' else 'm2s'}"
        self.token_key = f"{prefix}/alive/{role}"
        self.peer_token_key = f"{prefix}/alive/{peer}"
        self.hello_key = f"{prefix}/hello/{role}"
        self.prefix = prefix
        self._session = None
        self._pub = None
        self._hello_pub = None
        self._sub = None
        self._hello_sub = None
        self._token = None
        self._live_sub = None
        self._sight_sub = None
        self._alive: set[str] = set()
        self._sightings: set[str] = set()
        self._alive_lock = threading.Lock()
        self._counters.update({"peer_appeared": 0, "peer_lost": 0, "receive_errors": 0})

    def _open(self) -> None:
        import zenoh

        cfg = build_config(mode=self.mode, listen=self.listen, connect=self.connect,
                           multicast_scouting=self.multicast_scouting, lease_ms=self.lease_ms,
                           keep_alive=self.keep_alive, tls=self.tls)
        try:
            self._session = zenoh.open(cfg)
        except Exception as exc:  # zenoh.ZError and friends
            raise LinkError(f"zenoh link ({self.mode}, listen={self.listen}, connect={self.connect}): "
                            f"cannot open session: {exc}") from None
        try:
            s = self._session
            self._pub = s.declare_publisher(self.tx_key, priority=zenoh.Priority.REAL_TIME, express=True,
                                            congestion_control=zenoh.CongestionControl.DROP)
            self._hello_pub = s.declare_publisher(self.hello_key, priority=zenoh.Priority.REAL_TIME, express=True,
                                                  congestion_control=zenoh.CongestionControl.DROP)
            self._sub = s.declare_subscriber(self.rx_key, self._on_sample)
            self._hello_sub = s.declare_subscriber(f"{self.prefix}/hello/*", self._on_sample,
                                                   allowed_origin=zenoh.Locality.REMOTE)
            self._live_sub = s.liveliness().declare_subscriber(self.peer_token_key, self._on_liveliness, history=True)
            self._sight_sub = s.liveliness().declare_subscriber(SIGHTINGS_KEY, self._on_sighting, history=True)
            self._token = s.liveliness().declare_token(self.token_key)
        except Exception as exc:
            self._teardown()
            raise LinkError(f"zenoh link: cannot declare {self.tx_key}/{self.rx_key}: {exc}") from None

    def _on_sample(self, sample) -> None:
        recv_ns = time.perf_counter_ns()
        try:
            data = sample.payload.to_bytes()
        except Exception:  # noqa: BLE001 - never raise into zenoh's thread
            self._count("receive_errors")
            return
        self._deliver(data, recv_ns)

    def _on_liveliness(self, sample) -> None:
        import zenoh

        key = str(sample.key_expr)
        with self._alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                if key not in self._alive:  # counters first: connected() then sees them
                    if self._counters["peer_appeared"] > 0:
                        self._count("reconnects")
                    self._count("peer_appeared")
                    self._alive.add(key)
            elif key in self._alive:
                self._count("peer_lost")
                self._alive.discard(key)

    def _on_sighting(self, sample) -> None:
        import zenoh

        key = str(sample.key_expr)
        if key.startswith(self.prefix + "/"):
            return  # this session's own sites: the peer's token is _on_liveliness's
        with self._alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._sightings.add(key)
            else:
                self._sightings.discard(key)

    def _send(self, data: bytes) -> bool:
        if len(data) > 3 and data[3] in _ANNOUNCED:
            self._hello_pub.put(data)  # heard by every site of the session, peer or not
            return True
        if not self._alive:
            return False
        self._pub.put(data)
        return True

    def connected(self) -> bool:
        return bool(self._alive)

    def _links(self) -> list[str]:
        """The remote addresses of this session's zenoh links (``tcp/10.0.0.2:7448``)."""
        s = self._session
        if s is None:
            return []
        try:
            return sorted(str(link.dst) for link in s.info.links())
        except Exception:  # noqa: BLE001 - diagnostics must never fail a caller
            return []

    def where(self) -> str:
        links = self._links()
        if links:
            return ", ".join(links)
        if self.connect:
            return ", ".join(self.connect)
        return ", ".join(self.listen) + " (listening)"

    def diagnosis(self) -> dict:
        """``kind``, ``connected``; ``mode``, ``listen``, ``connect``, ``prefix`` (this session's
        key expressions), ``links`` (remote addresses of the zenoh links), ``peer_token``
        (the peer's liveliness token is alive) and ``others``: ``(namespace, session id,
        role)`` of every hapbridge site of another namespace or session in sight."""
        d = super().diagnosis()
        with self._alive_lock:
            sightings = sorted(self._sightings)
            token = bool(self._alive)
        others = []
        for key in sightings:
            parts = key.split("/")  # hapbridge/<ns>/<session>/alive/<role>
            if len(parts) == 5:
                try:
                    others.append((parts[1], int(parts[2], 16), parts[4]))
                except ValueError:
                    continue
        d.update(mode=self.mode, listen=list(self.listen), connect=list(self.connect), prefix=self.prefix,
                 links=self._links(), peer_token=token, others=others)
        return d

    def peers(self) -> list[str]:
        """zenoh ids of the directly connected peers/routers (diagnostics)."""
        if self._session is None:
            return []
        info = self._session.info
        return [str(z) for z in list(info.peers_zid()) + list(info.routers_zid())]

    def _teardown(self) -> None:
        for name in ("_token", "_sight_sub", "_live_sub", "_hello_sub", "_sub", "_hello_pub", "_pub"):
            obj = getattr(self, name)
            setattr(self, name, None)
            if obj is not None:
                try:
                    obj.undeclare()
                except Exception:  # noqa: BLE001 - best effort on the way out
                    pass
        if self._session is not None:
            try:
                self._session.close()
            except Exception:  # noqa: BLE001
                pass
            self._session = None
        with self._alive_lock:
            self._alive.clear()
            self._sightings.clear()

    def _close(self) -> None:
        self._teardown()


def from_config(t, role: str) -> ZenohLink:
    """Build from a validated ``[link]`` :class:`~hapbridge.validate.Table`."""
    from hapbridge.bridge.net.links import namespace_of

    mode = t.string("mode", "peer", choices=("peer", "client"))
    tls = parse_tls(t.table("tls")) if t.has("tls") else None
    listen = check_endpoints(t.key("listen"), t.raw("listen", []), tls=tls is not None)
    connect = check_endpoints(t.key("connect"), t.raw("connect", []), tls=tls is not None)
    if mode == "client":
        if not connect:
            raise ConfigError(t.key("connect"), connect, "client mode needs the router's endpoint(s)")
        if listen:
            raise ConfigError(t.key("listen"), listen, "a client does not listen (use mode = \"peer\")")
    elif not listen and not connect:
        if tls is not None:
            raise ConfigError(t.key("listen"), listen, "with TLS give the tls/... endpoints explicitly")
        if role == "master":
            listen = [DEFAULT_PEER_ENDPOINT]
        else:
            connect = [DEFAULT_PEER_ENDPOINT]
    lease_ms = t.integer("lease_ms", 500, minimum=50, maximum=60000)
    keep_alive = t.integer("keep_alive", 4, minimum=1, maximum=100)
    return ZenohLink(role, namespace=namespace_of(t), session_id=t.integer("session_id", 0),
                     mode=mode, listen=listen, connect=connect,
                     multicast_scouting=t.boolean("multicast_scouting", False),
                     lease_ms=lease_ms, keep_alive=keep_alive, tls=tls)
