"""The processes of a Ray instance a test started, and the loopback check of
their sockets (test_actor's single node, test_lost_node's two)."""

from __future__ import annotations

import ipaddress

import psutil


def with_descendants(roots: list[psutil.Process]) -> list[psutil.Process]:
    """``roots`` and all their descendants, each once (a root that exited while
    being walked keeps its place, without children)."""
    procs = {p.pid: p for p in roots}
    for p in roots:
        try:
            procs.update({c.pid: c for c in p.children(recursive=True)})
        except psutil.NoSuchProcess:
            pass
    return list(procs.values())


def is_loopback(ip: str) -> bool:
    """Whether an address is on the loopback interface; an IPv6 socket on
    ``::ffff:127.0.0.1`` is the IPv4 loopback too."""
    addr = ipaddress.ip_address(ip)
    return (getattr(addr, "ipv4_mapped", None) or addr).is_loopback
