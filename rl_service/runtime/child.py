"""Child processes started from a function spec: a dotted function path and JSON-able kwargs.

A process that hands work to child processes (the per-family processes of
:func:`rl_service.runtime.parallel.run_per_task`, the data-parallel ranks of
:func:`learner.distributed.launch`) names the function each child runs and its keyword
arguments in a :class:`FunctionSpec`, not a command line. The child is
``python -m rl_service.runtime.child``: it reads the spec as JSON on its standard input
(a file the parent wrote, see :func:`spec_stdin`), imports the function and calls it.

What the child reports: an ``int`` the function returns is its exit status (anything else
is 0; ``SystemExit`` passes through); a bad input (``ValueError``, which includes a bad
config, ``FileNotFoundError`` or a failed child of its own) is one line ``navrl: error:
...`` on stderr and exit status 2, as ``navrl`` itself; Ctrl-C is 130. Any other error is
a traceback (exit 1). The environment (thread counts, the progress pipe) is the parent's
business: the child keeps the one it was given.

Call sequence, parent side::

    spec = FunctionSpec("learner.sft.collect.collect_part", {"task": "vln", ...})
    with spec_stdin(spec) as stdin:
        proc = subprocess.Popen(child_argv(), stdin=stdin, ...)

Offers:
    FunctionSpec, child_argv, spec_stdin, run_spec, main (the child's entry point).
"""

from __future__ import annotations

import contextlib
import importlib
import json
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import IO, Any

__all__ = ["FunctionSpec", "WorkerFailed", "child_argv", "main", "run_spec", "spec_stdin"]


class WorkerFailed(RuntimeError):
    """Some child process exited with an error (``navrl`` reports it, exit 2).

    :mod:`rl_service.runtime.parallel` raises it for its per-task children and re-exports it.
    """


MODULE = "rl_service.runtime.child"  # what ``python -m`` runs in the child


@dataclass(frozen=True)
class FunctionSpec:
    """What a child process runs: ``target(**kwargs)``.

    Attributes:
        target: Dotted path of a module-level function, e.g.
            ``"learner.sft.collect.collect_part"``.
        kwargs: Its keyword arguments; JSON-able (str, numbers, bools, None, lists, dicts).
    """

    target: str
    kwargs: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        """The spec as JSON text (raises ``TypeError`` for arguments JSON cannot hold)."""
        return json.dumps({"target": self.target, "kwargs": self.kwargs})

    @classmethod
    def from_json(cls, text: str) -> FunctionSpec:
        """The spec of :meth:`to_json`'s text.

        Raises:
            ValueError: Not a JSON object with a string ``target`` and an object ``kwargs``.
        """
        obj = json.loads(text)
        if (
            not isinstance(obj, dict)
            or not isinstance(obj.get("target"), str)
            or not isinstance(obj.get("kwargs", {}), dict)
        ):
            raise ValueError(
                f"function spec: expected {{'target': 'module.function', 'kwargs': {{...}}}}, "
                f"got {text[:200]!r}"
            )
        return cls(obj["target"], obj.get("kwargs", {}))

    def resolve(self):
        """The function ``target`` names (its module imported).

        Raises:
            ValueError: ``target`` is not ``module.function`` of an importable module.
        """
        module, _, name = self.target.rpartition(".")
        if not module:
            raise ValueError(f"function spec: expected 'module.function', got {self.target!r}")
        fn = getattr(importlib.import_module(module), name, None)
        if not callable(fn):
            raise ValueError(f"function spec: {module} has no function {name!r}")
        return fn


def child_argv() -> list[str]:
    """The command line of a child: ``python -m rl_service.runtime.child`` (spec on stdin)."""
    return [sys.executable, "-m", MODULE]


@contextlib.contextmanager
def spec_stdin(spec: FunctionSpec) -> Iterator[IO[bytes]]:
    """A file holding ``spec`` as JSON, at its start: the child's stdin (closed on exit).

    A file, not a pipe: the parent never blocks on a child that has not read it yet, and a
    child that exits without reading it breaks nothing.
    """
    data = spec.to_json().encode()
    with tempfile.TemporaryFile() as f:
        f.write(data)
        f.seek(0)
        yield f


def run_spec(spec: FunctionSpec) -> int:
    """Call the function of ``spec``; its exit status (an ``int`` returned, else 0)."""
    result = spec.resolve()(**spec.kwargs)
    return result if isinstance(result, int) and not isinstance(result, bool) else 0


def main() -> int:
    """The child: read the spec on stdin, run it, report as ``navrl`` does (module docstring)."""
    try:
        return run_spec(FunctionSpec.from_json(sys.stdin.read()))
    except (FileNotFoundError, ValueError, WorkerFailed) as exc:  # ConfigError is a ValueError
        print(f"navrl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("navrl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
