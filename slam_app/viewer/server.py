"""A viser server on exactly the requested address: viser moves to the next free port when the
one asked for is taken, which would print a URL that points at someone else's server."""

from __future__ import annotations

import errno
import socket

import viser

from slam_app.errors import InputError


def check_address(host: str, port: int) -> None:
    """InputError unless ``host:port`` can be bound now (a valid port, a local address, free)."""
    if not 1 <= port <= 65535:
        raise InputError(None, f"--port {port} is not a TCP port (1-65535)")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise InputError(None, f"--host {host!r} is not an address of this machine: {exc.strerror}") from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise InputError(None, f"port {port} on {host} is taken (another viewer?): choose one with "
                                       "--port") from None
            raise InputError(None, f"cannot serve on {host}:{port}: {exc.strerror}") from None


def start_server(host: str, port: int) -> viser.ViserServer:
    """A viser server bound to ``host:port`` itself, or InputError."""
    check_address(host, port)
    server = viser.ViserServer(host=host, port=port, verbose=False)
    if server.get_port() != port:  # taken between the check and viser's bind
        server.stop()
        raise InputError(None, f"port {port} on {host} is taken (another viewer?): choose one with --port")
    return server
