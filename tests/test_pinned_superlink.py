"""What server/pinned_superlink.py wraps in flwr 1.42 has not changed, and its budget counts as it says.
(The refusals themselves, against a real server: tests/test_reply_cap.py.)"""

from __future__ import annotations

import hashlib
import inspect

from server.pinned_superlink import SUPERLINK, ReplyCap, launcher


def digest(obj) -> str:
    return hashlib.sha256(inspect.getsource(obj).encode()).hexdigest()[:16]


def test_the_wrapped_fleet_handlers_and_their_callers_are_flowers_1_42():
    import flwr
    from flwr.server.superlink.fleet.grpc_rere import fleet_servicer
    from flwr.superlink.routers.fleet import router
    from flwr.superlink.servicer.fleet import fleet_handlers

    assert flwr.__version__.startswith("1.42."), "flwr changed: reread server/pinned_superlink.py's handlers"
    pinned = {
        fleet_handlers.push_messages: "70c2fe927c6693b0",
        fleet_handlers.push_object: "df7e96f1188e0a40",
        router.fleet_push_messages: "925bc195db096d43",
        router.fleet_push_object: "1910dcd9cc2f0b55",
    }
    for function, expected in pinned.items():
        assert digest(function) == expected, f"flwr's {function.__qualname__} changed: reread it"
    # both Fleet transports look the handlers up on the module at call time, which is what install() replaces
    for caller in (router.fleet_push_messages, router.fleet_push_object):
        assert "fleet_handlers.push_" in inspect.getsource(caller)
    servicer = inspect.getsource(fleet_servicer)
    assert "fleet_handlers.push_messages(" in servicer and "fleet_handlers.push_object(" in servicer


def test_a_session_takes_bytes_up_to_its_budget_and_unknown_sessions_none():
    cap = ReplyCap(objects=10, nbytes=100)
    assert cap.take("s", 1) is not None  # no reply opened it
    cap.opened("s")
    assert cap.take("s", 60) is None and cap.take("s", 40) is None
    assert "100 bytes" in str(cap.take("s", 1))
    assert cap.take("", 1) is not None  # Flower's legacy sessionless push finds no budget either


def test_the_launcher_is_named_as_flowers_so_the_superlink_is_found_by_it(tmp_path):
    command = launcher(tmp_path / "bin")
    assert command[1].endswith(f"/{SUPERLINK}") and "superlink_main()" in (tmp_path / "bin" / SUPERLINK).read_text()
