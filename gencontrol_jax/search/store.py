"""The run folder: resolved config, append-only event log, best controller.

Layout::

    RUN/
      config.json        resolved settings of the run (policy, budgets, seed, ...)
      problem.pkl        the plant/scenario batches and objective (to resume)
      events.jsonl       one JSON object per line, appended and fsync-ed as it happens
      best/controller.py source of the best controller
      best/gains.eqx     its leaves (equinox.tree_serialise_leaves)
      best/summary.json  J, gains, metrics, diagnosis

Every event has ``type``, ``time`` and ``seq``. A killed run loses at most the line
being written; :meth:`RunStore.events` skips a torn last line.
"""

import base64
import json
import os
import pickle
import time
from pathlib import Path

import equinox as eqx
import numpy as np


def _default(o):
    if isinstance(o, np.ndarray | np.generic):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


class RunStore:
    def __init__(self, root: Path | str):
        self.root = Path(root)
        self.events_path = self.root / "events.jsonl"
        self._seq = len(self.events()) if self.events_path.exists() else 0

    @classmethod
    def create(cls, root: Path | str, config: dict, problem) -> "RunStore":
        root = Path(root)
        if (root / "events.jsonl").exists():
            raise FileExistsError(
                f"{root} already holds a run; resume it or choose another --out folder"
            )
        root.mkdir(parents=True, exist_ok=True)
        (root / "config.json").write_text(json.dumps(config, indent=2, default=_default))
        with open(root / "problem.pkl", "wb") as f:
            pickle.dump(problem, f)
        store = cls(root)
        store.append("run_started", config=config)
        return store

    @property
    def config(self) -> dict:
        return json.loads((self.root / "config.json").read_text())

    def problem(self):
        with open(self.root / "problem.pkl", "rb") as f:
            return pickle.load(f)

    def append(self, type_: str, **data) -> dict:
        event = {"seq": self._seq, "type": type_, "time": time.time(), **data}
        line = json.dumps(event, default=_default)
        with open(self.events_path, "a") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())
        self._seq += 1
        return event

    def events(self, type_: str | None = None) -> list[dict]:
        if not self.events_path.exists():
            return []
        out = []
        for line in self.events_path.read_text().splitlines():
            try:
                e = json.loads(line)
            except json.JSONDecodeError:
                continue  # a torn last line from a killed process
            if type_ is None or e.get("type") == type_:
                out.append(e)
        return out

    def attempts(self) -> list:
        """Every design attempt (:class:`~.history.Attempt`), with the finalist checks
        that ran after the rounds folded in."""
        from .history import Attempt

        events = self.events()
        by_id = {}  # one per id, the last logged (a folder written before resumes logged
        for e in events:  # a reused attempt once only may hold it twice)
            if e["type"] in ("attempt", "attempt_verified"):
                if e["type"] == "attempt" or e["attempt"]["id"] in by_id:
                    by_id[e["attempt"]["id"]] = Attempt.from_dict(e["attempt"])
        return [by_id[i] for i in sorted(by_id)]

    def save_best(self, source: str, leaves: str, summary: dict) -> None:
        """Write the best controller: its source, its serialised gains (``leaves``: the
        base64 text a worker produced with ``eqx.tree_serialise_leaves``; the design
        process never builds the candidate's module) and its summary."""
        best = self.root / "best"
        best.mkdir(exist_ok=True)
        tmp = best / "controller.py.tmp"
        tmp.write_text(source)
        tmp.replace(best / "controller.py")
        (best / "gains.eqx.tmp").write_bytes(base64.b64decode(leaves))
        (best / "gains.eqx.tmp").replace(best / "gains.eqx")
        (best / "summary.json").write_text(json.dumps(summary, indent=2, default=_default))


def load_best(run_dir: Path | str):
    """Load the best controller of a run folder back into an identical module.

    The source is loaded through the capability loader (:mod:`.restricted`): in your
    session it can reach nothing but the allowed array functions.
    """
    from .restricted import load_controller_class

    run_dir = Path(run_dir)
    source = (run_dir / "best" / "controller.py").read_text()
    nominal = json.loads((run_dir / "config.json").read_text())["nominal"]
    cls = load_controller_class(source)
    skeleton = cls.default(nominal)
    return eqx.tree_deserialise_leaves(run_dir / "best" / "gains.eqx", skeleton)
