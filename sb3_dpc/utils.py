"""Small shared helpers: seeds of the random streams, typed ``key:value`` parsing for the CLIs, atomic file writes and
the machine a wall clock was measured on."""

import json
import math
import numbers
import os
import platform
import tempfile
from collections.abc import Sequence
from typing import Any

import numpy as np
import yaml


def continuation_seed(seed: int, steps: int) -> int:
    """The seed of what continues at env step ``steps`` a run seeded ``seed``: a new stream, not the first one again."""
    return int(np.random.SeedSequence([seed, steps]).generate_state(1)[0])


#: the independent random streams an agent seeded ``s`` draws from besides SB3's own (``default_rng(s)`` of the first
#: training env and of the action space, ``torch.manual_seed(s)``): children of ``SeedSequence(s)``, see ``spawned_seed``
KSTEP_STREAM, ROLLOUT_STREAM, WORLD_MODEL_STREAM = 0, 1, 2


def spawned_seed(seed: int, stream: int) -> int:
    """
    The integer seed of child ``stream`` of ``SeedSequence(seed)`` (``SeedSequence(seed).spawn(stream + 1)[stream]``).

    Its random words are independent of ``numpy.random.default_rng(seed)``, of ``torch.manual_seed(seed)`` and of the
    other children, where seeding two generators with ``seed`` itself gives both the same words.
    """
    return int(np.random.SeedSequence(seed, spawn_key=(stream,)).generate_state(1)[0])


def is_int(value: Any) -> bool:
    """An integer (Python's or numpy's), not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def is_number(value: Any) -> bool:
    """A real number (Python's or numpy's), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def is_sequence(value: Any) -> bool:
    """A list, tuple or 1-d array of values (not a string, a scalar or a mapping)."""
    if isinstance(value, np.ndarray):
        return value.ndim == 1
    return isinstance(value, Sequence) and not isinstance(value, (str, bytes))


def check_number(
    name: str,
    value: object,
    low: float,
    high: float = float("inf"),
    integer: bool = False,
    open_low: bool = False,
    what: str = "",
) -> None:
    """
    Raise a ValueError unless ``value`` is a finite number (an integer if ``integer``; never a bool) in [low, high]
    ((low, high] if ``open_low``).

    :param what: appended to the message after the allowed range, e.g. " (the bridge needs both proxies)"
    """
    kind = numbers.Integral if integer else numbers.Real
    valid = isinstance(value, kind) and not isinstance(value, bool) and math.isfinite(value)  # type: ignore[arg-type]
    if valid and (value > low if open_low else value >= low) and value <= high:  # type: ignore[operator]
        return
    if high == float("inf"):
        allowed = f"{'an integer' if integer else 'a finite number'} {'>' if open_low else '>='} {low}"
    else:
        allowed = f"{'an integer' if integer else 'a number'} in {'(' if open_low else '['}{low}, {high}]"
    raise ValueError(f"{name} must be {allowed}{what}, got {value!r}")


def check_flag(name: str, value: object) -> None:
    """Raise a ValueError unless ``value`` is a bool (numpy's included), not a truthy stand-in such as "no" or 1."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")


def parse_key_values(pairs: Sequence[str] | None, flag: str = "--kwargs") -> dict[str, Any]:
    """
    Parse ``["a:1", "b:[64, 64]", "c:paper"]`` into ``{"a": 1, "b": [64, 64], "c": "paper"}``.

    Values are read as YAML scalars / flow sequences (typed, never ``eval``-ed).

    :param pairs: the ``key:value`` strings
    :param flag: the CLI flag, named in errors
    """
    parsed: dict[str, Any] = {}
    for pair in pairs or []:
        key, sep, value = pair.partition(":")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"{flag} expects key:value pairs, got {pair!r}")
        if key in parsed:
            raise ValueError(f"{flag} gives {key!r} twice; give each key once")
        try:
            parsed[key] = yaml.safe_load(value) if value.strip() else None
        except yaml.YAMLError as error:
            raise ValueError(f"{flag}: cannot parse the value of {key!r} ({value!r}): {error}") from error
    return parsed


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and ``os.replace``."""
    folder = os.path.dirname(os.fspath(path)) or "."
    os.makedirs(folder, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", dir=folder, delete=False, suffix=".tmp") as handle:
        try:
            handle.write(text)
        except BaseException:
            handle.close()
            os.unlink(handle.name)
            raise
    try:
        os.chmod(handle.name, 0o644)  # tempfile creates 0600; results are meant to be read by others
        os.replace(handle.name, path)
    except BaseException:
        os.unlink(handle.name)
        raise


def atomic_write_json(path: str | os.PathLike[str], payload: Any) -> None:
    """JSON version of :func:`atomic_write_text`."""
    atomic_write_text(path, json.dumps(payload, indent=1) + "\n")


#: where :func:`machine` reads the CPU on Linux
CPUINFO = "/proc/cpuinfo"


def machine() -> dict[str, Any]:
    """
    The machine this process runs on, as timings record it: the CPU (``/proc/cpuinfo``'s model name with its family
    and model numbers on Linux, since one model name such as "AMD EPYC" covers several generations; else
    ``platform.processor()``), its logical cores, torch's intra-op threads and version, and the host name.

    Wall clocks are comparable only between runs on one machine (``results/perf/machines.md``).
    """
    import torch as th

    fields: dict[str, str] = {}
    try:
        with open(CPUINFO) as handle:
            for line in handle:
                key, _, value = line.partition(":")
                if not key.strip():
                    break  # the first processor's block ends at its blank line
                fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    cpu = fields.get("model name") or platform.processor() or platform.machine()
    if "cpu family" in fields and "model" in fields:
        cpu = f"{cpu} (family {fields['cpu family']}, model {fields['model']})"
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch_threads": th.get_num_threads(),
        "torch": th.__version__,
        "host": platform.node(),
    }
