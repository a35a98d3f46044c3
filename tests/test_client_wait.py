"""prose.client.wait_until_up: polls a URL until it answers 200, and says why when it does not."""

import subprocess
import sys

import pytest

from prose.client import ServiceUnavailable, wait_until_up
from prose.eval.fake_openai import FakeOpenAI, free_port


def test_returns_once_the_url_answers_200():
    with FakeOpenAI() as server:  # GET /v1/models answers 200
        wait_until_up(server.base_url, "/models", timeout_s=5.0, interval_s=0.05)


def test_a_process_that_exits_ends_the_wait_with_its_code():
    proc = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    proc.wait(10)
    with pytest.raises(
        ServiceUnavailable, match="exited with code 3 before GET http://127.0.0.1:.*/healthz answered 200"
    ):
        wait_until_up(f"http://127.0.0.1:{free_port()}", "/healthz", proc, timeout_s=5.0)


def test_nothing_listening_times_out_naming_the_url():
    url = f"http://127.0.0.1:{free_port()}"
    with pytest.raises(ServiceUnavailable, match=f"GET {url}/readyz did not answer 200 within 1 s"):
        wait_until_up(url + "/", "/readyz", timeout_s=1.0, interval_s=0.1)
    with FakeOpenAI() as server:  # answers 404 on other paths: never up
        with pytest.raises(ServiceUnavailable, match="did not answer 200"):
            wait_until_up(server.base_url, "/nope", timeout_s=0.5, interval_s=0.1)
