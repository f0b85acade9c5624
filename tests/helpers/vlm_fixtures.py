"""Fixtures of the VLM tests (imported by name: a conftest.py here would shadow tests/conftest.py): a local OpenAI-compatible server on 127.0.0.1 and fast client settings.

All traffic stays on 127.0.0.1. Timeouts and backoffs are short so that every fault test takes a
fraction of a second.
"""

import pytest

from cerl_deploy.experts.vlm.client import VLMClient, VLMConfig
from tests.helpers.fake_vlm_server import FakeVLMServer

FAST = dict(timeout_s=2.0, backoff_s=0.01, backoff_max_s=0.05, max_attempts=4)


@pytest.fixture
def server():
    with FakeVLMServer(hang_s=10.0) as srv:
        yield srv


@pytest.fixture
def make_client(server):
    clients = []

    def make(**settings):
        client = VLMClient(VLMConfig(server.url, "oracle-echo", **{**FAST, **settings}), seed=0)
        clients.append(client)
        return client

    yield make
    for client in clients:
        client.close()
