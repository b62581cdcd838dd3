"""Issue 13 part 5: a schema-based fuzzer (schemathesis) over the console's OpenAPI, against the
real app (fake supervisor, real store, real uvicorn), valid and invalid requests as the operator,
invalid ones as the reviewer: no request it makes
gets a 5xx, and no response names a server path.

Kept to about a minute: a fixed number of examples per operation, derandomised (reproducible).
"""

from __future__ import annotations

import pytest

schemathesis = pytest.importorskip("schemathesis", reason="`pip install -e '.[test]'` installs schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402  (after the importorskip)
from hypothesis.errors import Unsatisfiable  # noqa: E402

from server.app import create_app  # noqa: E402
from server.settings import REPO_ROOT  # noqa: E402
from tests.api.conftest import OPERATOR, REVIEWER, fake_settings  # noqa: E402
from tests.api.console_fake import SCENES, TASK  # noqa: E402

EXAMPLES = 20


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """The app under a real uvicorn server (its own event loop, real HTTP), one session running."""
    import threading

    import httpx
    import uvicorn

    from server.main import listen_socket
    from tests.api.conftest import wait_for
    from tests.api.test_security_live import _free_port

    app = create_app(fake_settings(tmp_path_factory.mktemp("fuzz")))
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", ws="websockets"))
    th = threading.Thread(target=server.run, kwargs={"sockets": [listen_socket("127.0.0.1", port)]}, daemon=True)
    th.start()
    wait_for(lambda: server.started)
    base = f"http://127.0.0.1:{port}"
    httpx.post(base + "/api/v1/sessions", json={"task": TASK, "scene": SCENES[0], "seed": 1},
               headers=OPERATOR, timeout=10).raise_for_status()
    yield app, base
    server.should_exit = True
    th.join(15)


def test_fuzz_openapi_no_server_errors(served):
    from hypothesis import given

    app, base = served
    schema = schemathesis.openapi.from_url(base + "/openapi.json", headers=OPERATOR)
    roots = [str(REPO_ROOT), str(app.state.console.store.data_dir.resolve())]
    seen: dict[int, int] = {}
    failures: list[str] = []
    modes = schemathesis.GenerationMode
    for headers, mode in ((OPERATOR, modes.POSITIVE), (OPERATOR, modes.NEGATIVE), (REVIEWER, modes.NEGATIVE)):
        for op in schema.get_all_operations():
            operation = op.ok()
            strategy = operation.as_strategy(generation_mode=mode)

            @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                      suppress_health_check=list(HealthCheck))
            def run(case):
                r = case.call(headers=headers)
                text = r.content.decode("utf-8", "replace")
                seen[r.status_code] = seen.get(r.status_code, 0) + 1
                if r.status_code >= 500:
                    failures.append(f"{operation.method.upper()} {case.formatted_path} → {r.status_code}: "
                                    f"{text[:200]}")
                for root in roots:
                    if root in text:
                        failures.append(f"{operation.method.upper()} {case.formatted_path} reveals {root!r}")
                assert len(r.content) < 2_000_000

            try:
                given(case=strategy)(run)()
            except Unsatisfiable:  # an operation with nothing to make invalid (no parameters, no body)
                pass
    print("status codes seen:", dict(sorted(seen.items())))
    assert not failures, "\n".join(failures[:20])
    assert sum(seen.values()) > 300 and any(400 <= s < 500 for s in seen), seen
