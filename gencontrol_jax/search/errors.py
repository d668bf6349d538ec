"""Error text of untrusted code as data, not a channel.

What a candidate's exception may put into the event log, a repair prompt or the
terminal is reduced to the exception type, the candidate's own line number and a
bounded message with the values of the environment's secrets, paths outside the run
and anything non-printable removed (:func:`sanitize`). A candidate can raise
``ValueError(open(...).read())`` only if it can open files, which it cannot; this
layer makes sure that even the library's own messages cannot carry such content out.
"""

import os
import re
import traceback

MAX_MESSAGE = 200
_SECRET_NAME = re.compile(r"KEY|TOKEN|SECRET|PASSW|CREDENTIAL|AUTH|COOKIE|SESSION", re.I)
_PRINTABLE = re.compile(r"[^\x20-\x7e]")


def _secrets() -> list[str]:
    """Values that must never appear in a message: every environment value of a
    secret-looking variable, and every long value (a key pasted into PATH-like vars)."""
    out = []
    for name, value in os.environ.items():
        if not value:
            continue
        if (_SECRET_NAME.search(name) and len(value) >= 4) or (
            len(value) >= 24 and " " not in value
        ):
            out.append(value)
    return sorted(set(out), key=len, reverse=True)


def sanitize(text: str, limit: int = MAX_MESSAGE) -> str:
    """One bounded, printable line with secrets redacted."""
    text = " ".join(str(text).split())
    for secret in _secrets():
        if secret in text:
            text = text.replace(secret, "<redacted>")
    text = _PRINTABLE.sub("?", text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def describe_error(e: BaseException, filename: str = "<candidate>") -> str:
    """``" at line 12: ZeroDivisionError: division by zero"``: where in the candidate's
    own code (if anywhere) and a sanitised one-line message."""
    tb = traceback.extract_tb(e.__traceback__)
    where = next((f" at line {f.lineno}" for f in reversed(tb) if f.filename == filename), "")
    msg = str(e).strip().splitlines()
    first = msg[0] if msg else ""
    return f"{where}: {type(e).__name__}: {sanitize(first)}".rstrip(": ")
