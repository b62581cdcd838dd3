"""Fixtures for the console API tests: the app factory over a temporary store, the real Supervisor
on a fake rig and gesture."""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.settings import Settings
from tests.api.console_fake import SCENES, TASK, fake_factory, make_fake_gesture, scene_task

#: the tokens of the API tests' consoles
OPERATOR_TOKEN = "operator-token-for-tests-0123456789"
REVIEWER_TOKEN = "reviewer-token-for-tests-9876543210"
OPERATOR = {"Authorization": f"Bearer {OPERATOR_TOKEN}"}
REVIEWER = {"Authorization": f"Bearer {REVIEWER_TOKEN}"}


def fake_settings(tmp_path, **kw) -> Settings:
    """The real app and Supervisor on the fake rig and gesture (tests/fakes.py)."""
    from core.tasks.steps import AckRefused

    kw = {"supervisor_factory": fake_factory, "list_scenes": lambda: list(SCENES), "scene_task": scene_task,
          "make_gesture": make_fake_gesture, "tasks": (TASK, "thread-grasp"),
          "operator_token": OPERATOR_TOKEN, "reviewer_token": REVIEWER_TOKEN,
          "allowed_hosts": ("127.0.0.1", "localhost", "::1", "testserver"), **kw}
    return Settings(data_dir=tmp_path / "data", viser=False, ack_refused=lambda: AckRefused, model_path=None,
                    supervisor_config=None, **kw)


@pytest.fixture
def client(tmp_path):
    """A TestClient that signs every request as the operator (a script with a bearer token)."""
    app = create_app(fake_settings(tmp_path))
    with TestClient(app, headers=OPERATOR) as c:
        yield c


def wait_for(fn, timeout=10.0, period=0.01):
    """Poll ``fn()`` until it returns something truthy (the control loop runs in real time)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = fn()
        if v:
            return v
        time.sleep(period)
    raise AssertionError(f"condition not met within {timeout} s")
