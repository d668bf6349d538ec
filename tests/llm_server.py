"""A tiny OpenAI-compatible chat-completions server on 127.0.0.1 for offline LLM tests.

It serves the recorded replies under ``tests/llm_replies/`` in the order a test queues
them; a queued integer is answered as that HTTP error status instead. It counts the
requests it receives. Bounded: it only answers what a test queues, on loopback.
:func:`recorded_conversation` reads the recorded design conversation of
``tests/llm_replies/conversation/`` (its README says who wrote it and how), and
:func:`comparable` puts a prompt in the form in which it is compared with the recorded one.
"""

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

REPLIES = Path(__file__).parent / "llm_replies"
CONVERSATION = REPLIES / "conversation"


def recorded_conversation() -> dict:
    """The recorded conversation: its system prompt and, in the order they were asked,
    the exchanges (``reply``: the reply file's name, ``queue``: what to queue on the
    server for it, ``round``, ``request``: modify or repair, ``target``: the attempt the
    prompt is about, ``parent``: the parent recorded for the new attempt, ``prompt``:
    the user prompt as it was sent)."""
    data = json.loads((CONVERSATION / "conversation.json").read_text())
    for e in data["exchanges"]:
        e["queue"] = f"conversation/{e['reply']}"
    return data


def comparable(prompt: str) -> str:
    """``prompt`` with the items of its nominal-values line sorted. The config loader
    builds the exogenous signals from a set, so the order of ``load_resistance`` and
    ``input_voltage`` in that line follows the process's string hashing (PYTHONHASHSEED);
    nothing else in a prompt depends on it."""
    head = "Nominal values the controller may use as constants: "
    lines = [
        head + ", ".join(sorted(line[len(head) :].split(", "))) if line.startswith(head) else line
        for line in prompt.splitlines()
    ]
    return "\n".join(lines)


class FakeOpenAI:
    def __init__(self):
        self.queue: list = []
        self.requests: list[dict] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                length = int(self.headers.get("Content-Length", 0))
                body = json.loads(self.rfile.read(length) or b"{}")
                server.requests.append({"path": self.path, "body": body})
                item = server.queue.pop(0) if server.queue else 500
                if isinstance(item, int):
                    self.send_response(item)
                    self.send_header("Content-Type", "application/json")
                    self.end_headers()
                    self.wfile.write(
                        json.dumps(
                            {"error": {"message": f"status {item}", "type": "server_error"}}
                        ).encode()
                    )
                    return
                reply = json.loads((REPLIES / f"{item}.json").read_text())
                payload = {
                    "id": f"chatcmpl-{len(server.requests)}",
                    "object": "chat.completion",
                    "created": 0,
                    "model": body.get("model", "fake"),
                    "choices": [
                        {
                            "index": 0,
                            "finish_reason": "stop",
                            "message": {"role": "assistant", "content": reply["content"]},
                        }
                    ],
                    "usage": {
                        "prompt_tokens": reply["prompt_tokens"],
                        "completion_tokens": reply["completion_tokens"],
                        "total_tokens": reply["prompt_tokens"] + reply["completion_tokens"],
                    },
                }
                data = json.dumps(payload).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()
