"""Command-line argument types the services share (and the live view, which base loads lazily)."""

from __future__ import annotations

import argparse

from netem.argtypes import check_address
from netem.proxy import Address

__all__ = ["address"]


def address(text: str) -> Address:
    """An argparse type: HOST:PORT as an Address; a bad one is argparse's one-line usage error."""
    try:
        check_address(text)
        return Address.parse(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
