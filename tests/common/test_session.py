"""Session errors name the endpoints the session was actually given."""

from __future__ import annotations

import socket

import pytest

from services.common.config import ZenohSettings
from services.common.session import SessionError, open_session


def test_a_refused_listen_names_the_endpoints_used_not_the_settings() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        settings = ZenohSettings(mode="router", connect=[], listen=["tcp/127.0.0.1:1"])
        with pytest.raises(SessionError) as info:
            open_session(settings, listen=[endpoint])  # as the router does after --listen
    assert f"listen=['{endpoint}']" in str(info.value)
    assert "tcp/127.0.0.1:1'" not in str(info.value)
