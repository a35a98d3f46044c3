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


def test_the_plausible_process_answers_each_pipeline_question_in_its_shape():
    """``--plausible`` (the deploy test's fake VLM) against the prompts the stages really send: an
    object list, a pair of listed markers, and "the same object" from both verification questions."""
    from prose.config import ListingConfig
    from prose.stages.correspondence.prompts import bin_prompt, markers_for, read_pairs, verify_prompt
    from prose.stages.listing import build_prompt

    port = free_port()
    cmd = [sys.executable, "-m", "prose.eval.fake_openai", "--port", str(port), "--plausible"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)

    def ask(text: str):
        body = {"model": "m", "messages": [{"role": "user", "content": [{"type": "text", "text": text}]}]}
        reply = httpx.post(f"http://127.0.0.1:{port}/v1/chat/completions", json=body).json()
        return json.loads(reply["choices"][0]["message"]["content"])

    try:
        proc.stdout.readline()
        names = ask(build_prompt(ListingConfig(), 2))
        assert names and all(isinstance(n, str) for n in names)
        markers = markers_for([4, 9], [3])  # reference nodes 4, 9 -> markers 1, 2; source node 3 -> 3
        pairs, rejected = read_pairs(ask(bin_prompt(markers, cross=False, views="context")), markers)
        assert pairs == [(4, 3)] and rejected == []
        assert ask(verify_prompt("verify_same")) == {"same": True}
        assert ask(verify_prompt("verify_different")) == {"different": False}
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
        proc.stdout.close()
