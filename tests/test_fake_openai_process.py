"""``python -m prose.eval.fake_openai``: the fake VLM as a process (the deploy test's container)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import httpx

from prose.eval.fake_openai import free_port
from tests.service.conftest import ROOT


def test_the_process_answers_every_completion_with_its_answer_and_stops_on_sigterm():
    port = free_port()
    cmd = [sys.executable, "-m", "prose.eval.fake_openai", "--port", str(port), "--answer", '["lamp"]']
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert "fake OpenAI-compatible server on 127.0.0.1:" in proc.stdout.readline()
        base = f"http://127.0.0.1:{port}/v1"
        assert httpx.get(f"{base}/models").json()["data"][0]["id"] == "fake-model"
        for _ in range(2):
            body = httpx.post(f"{base}/chat/completions", json={"model": "m", "messages": []}).json()
            assert json.loads(body["choices"][0]["message"]["content"]) == ["lamp"]
            assert body["model"] == "m"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
