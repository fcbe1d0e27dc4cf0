"""pyigtl clients on loopback standing in for 3D Slicer's OpenIGTLinkIF."""

from __future__ import annotations

import pyigtl
import pytest

from server.igtl import PolyDataMessage


@pytest.fixture
def polydata(monkeypatch):
    """pyigtl clients in this test decode POLYDATA (pyigtl 0.3.4 cannot on its own)."""
    monkeypatch.setitem(pyigtl.messages.message_type_to_class_constructor, "POLYDATA", PolyDataMessage)


@pytest.fixture
def client_factory(polydata):
    """``make(port)``: a connected-on-demand pyigtl client, stopped after the test."""
    clients: list[pyigtl.OpenIGTLinkClient] = []

    def make(port: int) -> pyigtl.OpenIGTLinkClient:
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
        clients.append(client)
        return client

    yield make
    for client in clients:
        client.stop()
