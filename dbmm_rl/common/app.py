"""The command-line apps' shared entry point: a Hydra app whose user errors are one line.

Every ``dbmm-*`` app is a function of its composed config decorated with :func:`hydra_app`::

    @hydra_app("fit", "dbmm-fit")
    def main(cfg: DictConfig) -> None:
        fit(cfg, HydraConfig.get().runtime.output_dir)

A :class:`~dbmm_rl.common.errors.UserError` (a bad record, a bad config key, an existing
checkpoint, a resume that does not match, ...) is printed as one line, ``<app>: error: <message>``
(``config error`` for a :class:`~dbmm_rl.common.config.ConfigError`), and the process exits with
status 2. So is a config Hydra cannot compose (an unknown key or group option, a value of the wrong
type, a mandatory ``???`` key left unset). Any other exception is a bug and keeps Hydra's traceback;
``HYDRA_FULL_ERROR=1`` shows the full traceback of a user error too.

The config is looked up in the package's ``conf/`` (:data:`~dbmm_rl.common.config.CONF_PATH`).
With ``log_key``, a config key naming a file (e.g. ``log=run.log``) adds that file to the log's
handlers for the run.

>>> def task(cfg):
...     raise UserError("records 'r.csv', line 3 (trial '0', t=1), column 'action': 'high' is not a number")
>>> try:
...     _report_user_errors(task, "dbmm-demo")(None)
... except SystemExit as stop:
...     print("exit status", stop.code)
exit status 2
"""
from __future__ import annotations

import contextlib
import functools
import logging
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import hydra
from omegaconf.errors import MissingMandatoryValue

from dbmm_rl.common.config import CONF_PATH, ConfigError
from dbmm_rl.common.errors import UserError
from dbmm_rl.common.memory import keep_freed_memory

__all__ = ["hydra_app", "one_line", "USER_ERROR_STATUS"]

#: exit status of a run stopped by a user error (as argparse's usage errors)
USER_ERROR_STATUS = 2


def _full_error() -> bool:
    return os.environ.get("HYDRA_FULL_ERROR", "") not in ("", "0")


def one_line(message: str) -> str:
    """``message`` on one line: its lines joined with ``; `` (a sentence's full stop is enough), the
    indented entries under a heading ending in ``:`` joined with commas; Hydra's "Config search
    path" listing is left out.

    >>> one_line("In 'config': Could not find 'env/x'\\n\\nAvailable options in 'env':\\n\\tbridge\\n\\trailway\\n"
    ...          "Config search path:\\n\\tprovider=hydra")
    "In 'config': Could not find 'env/x'; Available options in 'env': bridge, railway"
    >>> one_line("Could not override 'loop.foo'.\\nTo append to your config use +loop.foo=1")
    "Could not override 'loop.foo'. To append to your config use +loop.foo=1"
    """
    out: list[str] = []
    listing = False
    for raw in str(message).splitlines():
        line = raw.strip()
        if not line:
            continue
        if line == "Config search path:":
            break
        if listing and raw[:1].isspace():
            out[-1] += (" " if out[-1].endswith(":") else ", ") + line
            continue
        listing = line.endswith(":")
        if out and not out[-1].endswith(":") and out[-1].endswith((".", ";")):
            out[-1] += " " + line
        else:
            out.append(line)
    return "; ".join(out)


def _exit_user_error(app: str, message: str, kind: str = "error") -> None:
    print(f"{app}: {kind}: {one_line(message)}", file=sys.stderr)
    sys.stderr.flush()
    raise SystemExit(USER_ERROR_STATUS)


def _report_user_errors(task: Callable[[Any], Any], app: str) -> Callable[[Any], Any]:
    """``task`` with a :class:`UserError` (or an unset mandatory key) turned into one line and exit 2."""
    @functools.wraps(task)
    def guarded(cfg: Any) -> Any:
        try:
            return task(cfg)
        except (UserError, MissingMandatoryValue) as err:
            if _full_error():
                raise
            if isinstance(err, MissingMandatoryValue):
                key = getattr(err, "full_key", None) or "?"
                _exit_user_error(app, f"config key {key!r} is missing: set it, e.g. {key}=...", "config error")
            _exit_user_error(app, str(err), "config error" if isinstance(err, ConfigError) else "error")

    return guarded


@contextlib.contextmanager
def _one_line_composition_errors(app: str, started: Callable[[], bool]) -> Iterator[None]:
    """Hydra's composition errors (unknown key, bad override, missing option) as one line, exit 2.

    Hydra prints them (without a traceback, over several lines, exit status 1) from
    ``hydra._internal.utils.run_and_report``, which runs the whole job; the wrapper here
    reports only the errors raised before the task function starts (``started()`` false) and
    passes every other to Hydra's own report. Without that hook (another Hydra version) Hydra's message is kept.
    """
    try:
        from hydra._internal import utils as hydra_utils
        from hydra.errors import CompactHydraException
        from omegaconf.errors import OmegaConfBaseException
    except ImportError:  # pragma: no cover - a Hydra without the hook: keep its messages
        yield
        return
    original = getattr(hydra_utils, "run_and_report", None)
    if original is None:  # pragma: no cover
        yield
        return

    def run_and_report(func: Callable[[], Any]) -> Any:
        try:
            return func()
        except (CompactHydraException, OmegaConfBaseException) as err:
            if _full_error() or started():
                return original(_reraise(err))
            parts = [str(err)]
            if isinstance(err.__cause__, OmegaConfBaseException):
                parts.append(_omegaconf_message(err.__cause__))
            elif isinstance(err, OmegaConfBaseException):
                parts = [_omegaconf_message(err)]
            _exit_user_error(app, "\n".join(parts), "config error")
        except Exception as err:  # a bug: Hydra's report, with the traceback
            return original(_reraise(err))

    hydra_utils.run_and_report = run_and_report
    try:
        yield
    finally:
        hydra_utils.run_and_report = original


def _reraise(err: BaseException) -> Callable[[], Any]:
    def again() -> Any:
        raise err

    return again


def _omegaconf_message(err: Exception) -> str:
    """An OmegaConf error's first line and its ``full_key`` (the rest is the schema's type names)."""
    lines = [line for line in str(err).splitlines() if line.strip()]
    head = lines[0] if lines else type(err).__name__
    key = next((line.strip()[len("full_key:"):].strip() for line in lines if line.strip().startswith("full_key:")), "")
    return f"{head} (config key {key!r})" if key and key not in head else head


def _add_log_file(path: str) -> logging.Handler:
    Path(path).expanduser().parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"))
    logging.getLogger().addHandler(handler)
    return handler


def hydra_app(config_name: str, app: str, *, log_key: str | None = None
              ) -> Callable[[Callable[[Any], Any]], Callable[..., Any]]:
    """Decorate an app's ``main(cfg)``: Hydra composes ``conf/<config_name>.yaml`` from the
    command line, user errors become one line and exit status 2 (module docstring).

    Args:
        config_name: the primary config in ``conf/`` (``"fit"`` for ``conf/fit.yaml``).
        app: the command's name, the first word of every message (``"dbmm-fit"``).
        log_key: a config key whose value, when set, is a file the run's log is written to too.

    ``main(cfg)`` called with a config runs the task directly (as ``hydra.main`` does), user
    errors included. Run from the command line, ``main()`` first sets the allocator to keep freed
    memory for reuse (:func:`~dbmm_rl.common.memory.keep_freed_memory`).
    """
    def decorate(task: Callable[[Any], Any]) -> Callable[..., Any]:
        def with_log(cfg: Any) -> Any:
            path = cfg.get(log_key) if log_key is not None else None
            if not path:
                return task(cfg)
            handler = _add_log_file(str(path))
            try:
                return task(cfg)
            finally:
                logging.getLogger().removeHandler(handler)
                handler.close()

        state = {"started": False}

        def started(cfg: Any) -> Any:
            state["started"] = True
            return with_log(cfg)

        guarded = _report_user_errors(functools.wraps(task)(started), app)
        hydra_main = hydra.main(config_path=CONF_PATH, config_name=config_name, version_base=None)(guarded)

        @functools.wraps(task)
        def main(cfg_passthrough: Any = None) -> Any:
            if cfg_passthrough is not None:
                return hydra_main(cfg_passthrough)
            keep_freed_memory()  # a command owns its process: reuse freed buffers (common.memory)
            state["started"] = False
            with _one_line_composition_errors(app, lambda: state["started"]):
                return hydra_main()

        return main

    return decorate
