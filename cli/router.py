"""``hapbridge router``: open a zenoh router for multi-site labs (:mod:`hapbridge.bridge.net.router`).

Examples::

    hapbridge router --listen tcp/127.0.0.1:7447
    hapbridge router --listen tcp/10.0.0.1:7447 --listen tcp/192.168.5.1:7447 --lease-ms 500

It runs until SIGINT or SIGTERM and exits 0.
"""

from __future__ import annotations

from hapbridge import logs
from hapbridge.bridge.net.router import DEFAULT_LISTEN, main
from hapbridge.errors import ConfigError


def add_arguments(parser) -> None:
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help=f"zenoh endpoint to listen on (repeatable; default {DEFAULT_LISTEN})")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT", default=[],
                        help="another router to connect to (repeatable; multi-router layouts)")
    parser.add_argument("--lease-ms", type=int, default=500, help="transport lease in ms (default 500)")
    parser.add_argument("--tls-root-ca", help="PEM of the CA the sites' certificates are signed by")
    parser.add_argument("--tls-cert", help="the router's certificate (PEM)")
    parser.add_argument("--tls-key", help="the router's private key (PEM)")
    parser.add_argument("--no-mtls", action="store_true", help="do not require client certificates")



def run(args) -> int:
    tls = None
    if args.tls_root_ca or args.tls_cert or args.tls_key:
        import os

        for flag, path in (("--tls-root-ca", args.tls_root_ca), ("--tls-cert", args.tls_cert),
                           ("--tls-key", args.tls_key)):
            if not path or not os.path.isfile(path):
                raise ConfigError(flag, path, "must be the path of an existing PEM file (all three TLS flags together)")
        tls = {"root_ca": args.tls_root_ca, "cert": args.tls_cert, "key": args.tls_key,
               "mutual": not args.no_mtls, "verify_name": True}
    logs.route_zenoh()
    return main(args.listen or [DEFAULT_LISTEN], args.connect, lease_ms=args.lease_ms, tls=tls)
