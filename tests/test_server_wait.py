"""A site looks for its server's port before starting the SuperNode (client/supernode.py): it goes on
once the port accepts, says once that it waits, leaves the way to a proxy alone, and gives up the wait
(handing over to Flower's own retries) after its limit."""

import socket
import threading
import time

from client.supernode import wait_for_server
from shared.federation.transport import spare_loopback_port


def test_waits_until_the_port_opens_and_says_so_once(capsys):
    port = spare_loopback_port()
    opened = threading.Event()
    server = socket.socket()

    def open_later():
        time.sleep(0.8)
        server.bind(("127.0.0.1", port))
        server.listen()
        opened.set()

    thread = threading.Thread(target=open_later)
    t0 = time.monotonic()
    thread.start()
    try:
        assert wait_for_server("127.0.0.1", port, env={}, wait=30)
        waited = time.monotonic() - t0
        assert opened.is_set() and 0.7 < waited < 10
    finally:
        thread.join()
        server.close()
    err = capsys.readouterr().err
    assert err.count("waiting for the server at 127.0.0.1:") == 1


def test_an_open_port_is_not_waited_for(capsys):
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        assert wait_for_server("127.0.0.1", server.getsockname()[1], env={}, wait=30)
    assert capsys.readouterr().err == ""


def test_gives_up_after_its_limit_and_leaves_proxied_sites_alone(capsys):
    port = spare_loopback_port()  # nothing listens there
    t0 = time.monotonic()
    assert not wait_for_server("127.0.0.1", port, env={}, wait=0.5)
    assert time.monotonic() - t0 < 5
    assert "still refuses" in capsys.readouterr().err
    # through a proxy this process may have no direct way out: no wait at all
    t0 = time.monotonic()
    assert wait_for_server("127.0.0.1", port, env={"HTTPS_PROXY": "http://proxy:3128"}, wait=30)
    assert time.monotonic() - t0 < 0.5
