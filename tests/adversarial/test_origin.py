"""Class 8: a web page on another site cannot drive the app (cross-site WebSocket hijacking), DNS rebinding
included; the app's own page, programs without an Origin and ``--allow-origin`` pages can."""

from __future__ import annotations

import urllib.request

import pytest
from websockets.exceptions import InvalidStatus

from .conftest import serve, wall_clock


@pytest.mark.parametrize("origin, host", [
    ("http://evil.example", None),
    ("https://evil.example", None),
    ("null", None),  # sandboxed iframes and file:// pages
    ("http://127.0.0.1:1", None),  # the right host on another port: another local web server
    ("http://evil.example:{port}", "evil.example:{port}"),  # DNS rebinding: evil.example resolved to 127.0.0.1
    ("http://127.0.0.1:{port}", "evil.example:{port}"),
])  # fmt: skip
def test_a_foreign_page_is_refused_at_the_handshake(served, origin, host):
    with wall_clock(30), pytest.raises(InvalidStatus) as refused:
        served.client(origin=origin.format(port=served.port), host=host and host.format(port=served.port))
    assert refused.value.response.status_code == 403
    assert b"--allow-origin" in refused.value.response.body


@pytest.mark.parametrize("origin", ["http://127.0.0.1:{port}", "http://localhost:{port}", None])
def test_the_apps_own_page_and_programs_connect(served, origin):
    with wall_clock(60):
        tab = served.tab(origin=origin and origin.format(port=served.port))
        tab.close()


def test_the_page_itself_is_served_to_anyone(served):
    request = urllib.request.Request(f"http://127.0.0.1:{served.port}/", headers={"Origin": "http://evil.example"})
    with urllib.request.urlopen(request, timeout=10) as response:
        assert response.status == 200  # the client code is public; its websocket is not


def test_allow_origin_adds_a_page(tmp_path):
    app = serve(tmp_path, "--allow-origin", "http://Tunnel.example:9000/", threads=1)
    try:
        with wall_clock(60):
            app.tab(origin="http://tunnel.example:9000").close()
            with pytest.raises(InvalidStatus):
                app.client(origin="http://tunnel.example:9001")
    finally:
        app.stop()


def test_a_handshake_with_two_origins_is_refused(served):
    import viser
    from websockets.sync.client import connect

    with wall_clock(30), pytest.raises(InvalidStatus) as refused:
        connect(
            f"ws://127.0.0.1:{served.port}/",
            origin=f"http://127.0.0.1:{served.port}",
            additional_headers={"Origin": "http://evil.example"},
            subprotocols=[f"viser-v{viser.__version__}"],
            open_timeout=15,
        )
    assert refused.value.response.status_code == 403
