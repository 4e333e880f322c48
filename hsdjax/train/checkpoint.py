"""Checkpoints of training runs (orbax) and the checks of run directories around them.

Checkpoints: `Checkpointer(directory)` wraps `orbax.checkpoint.CheckpointManager` with only the
API that is stable across orbax-checkpoint 0.11.x and 0.12.x: `CheckpointManagerOptions`,
`args.Composite` of `args.StandardSave` / `args.StandardRestore` (the state) and `args.JsonSave` /
`args.JsonRestore` (the run's config and the state's layout). A step directory holds three items:

    checkpoints/<step>/state    the TrainState's arrays, one entry per leaf, named by tree path
    checkpoints/<step>/config   the run's configuration (JSON)
    checkpoints/<step>/layout   {leaf path: [shape, dtype]} of every leaf (JSON), checked on restore

Crash safety (what orbax guarantees, and what this class adds):
- orbax writes a step into `<step>.orbax-checkpoint-tmp-<timestamp>/` and renames it to `<step>/`
  only once every item is written (`AtomicRenameTemporaryPath`, orbax's default on local and
  POSIX file systems; on GCS it writes `commit_success.txt` last instead). A run killed mid-save
  leaves only the temporary directory, which orbax never lists as a step, so the previous step
  stays the latest; `cleanup_tmp_directories=True` deletes such leftovers when the next
  `Checkpointer` opens the directory.
- orbax does NOT check what is inside a finalized `<step>/`: one damaged afterwards (contents
  deleted, a copy cut short) is still listed and fails to restore. `latest_step`, `saved_config`
  and `restore` therefore only consider steps whose three items are present, and `restore` falls
  back to the next older step (with a warning) when reading a step fails. A later `save` of a
  step at or below a damaged one deletes the damaged one first (orbax refuses to save a step at
  or before its latest one).
- `max_to_keep=2`: the newest checkpoint and the one before it, so one damaged step never loses
  the run.

Saves are asynchronous: `save` copies every array to host memory before returning (so the caller
may donate or update the state at once: `pretrain` donates it to the next chunk) and orbax
writes the copies in a background thread; `wait()` blocks until they are on disk. Zero-size
arrays (mjx.Data has several) cannot be saved by orbax; they are left out and taken from the
restore template, whose shapes they have by construction.
The exported skill that high-level training loads is `hsdjax.agents.skill`'s.
"""

from __future__ import annotations

import json
import re
import shutil
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

MAX_TO_KEEP = 2
_ITEMS = ("state", "config", "layout")

# ------------------------------------------------------------------------------------------------
# Flattening: a TrainState <-> a flat dict of arrays named by tree path


def _leaf_name(path) -> str:
    tokens = re.findall(r"[A-Za-z0-9_]+", jax.tree_util.keystr(path))
    return "__".join(tokens) or "root"


def _flatten(tree: Any) -> tuple[list[str], list[Any], Any]:
    leaves_with_paths, treedef = jax.tree_util.tree_flatten_with_path(tree)
    names = [_leaf_name(p) for p, _ in leaves_with_paths]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"state leaves with clashing checkpoint names: {dup[:5]}")
    return names, [leaf for _, leaf in leaves_with_paths], treedef


def _layout(names: list[str], leaves: list[Any]) -> dict[str, list]:
    return {
        n: [list(np.shape(x)), str(np.dtype(x.dtype))] for n, x in zip(names, leaves, strict=True)
    }


def _layout_diff(saved: dict, expected: dict) -> str:
    missing = sorted(set(expected) - set(saved))
    extra = sorted(set(saved) - set(expected))
    changed = sorted(n for n in set(saved) & set(expected) if saved[n] != expected[n])
    parts = []
    if missing:
        parts.append(f"not in the checkpoint: {missing[:5]}")
    if extra:
        parts.append(f"only in the checkpoint: {extra[:5]}")
    if changed:
        n = changed[0]
        parts.append(
            f"{len(changed)} leaves differ in shape/dtype, e.g. {n}: checkpoint {saved[n]}, "
            f"template {expected[n]}"
        )
    return "; ".join(parts)


# ------------------------------------------------------------------------------------------------
# Checkpointer


class Checkpointer:
    """Asynchronous, crash-safe checkpoints of a pytree and a JSON config (see the module doc)."""

    def __init__(self, directory: str | Path):
        self.directory = Path(directory).expanduser().resolve()
        options = ocp.CheckpointManagerOptions(
            max_to_keep=MAX_TO_KEEP,
            create=True,
            cleanup_tmp_directories=True,
            enable_async_checkpointing=True,
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options)
        self.restored_step: int | None = None  # the step `restore` last read

    # -- steps ---------------------------------------------------------------------------------

    def _is_complete(self, step: int) -> bool:
        step_dir = self.directory / str(step)
        return all(
            (step_dir / item).is_dir() and any((step_dir / item).iterdir()) for item in _ITEMS
        )

    def _complete_steps(self) -> list[int]:
        """Finalized steps whose items are all present, newest first."""
        steps = sorted(self._manager.all_steps(), reverse=True)
        # orbax lists a step of this manager as soon as its async save starts, while it is still
        # written under a temporary name: no `<step>/` yet means in flight, not damaged.
        steps = [s for s in steps if (self.directory / str(s)).is_dir()]
        good = [s for s in steps if self._is_complete(s)]
        for s in steps:
            if s not in good:
                warnings.warn(
                    f"checkpoint step {s} in {self.directory} is incomplete (damaged after it was "
                    "written); ignoring it",
                    stacklevel=3,
                )
        return good

    def latest_step(self) -> int | None:
        """The newest complete checkpoint on disk (an in-flight async save is not counted)."""
        steps = self._complete_steps()
        return steps[0] if steps else None

    # -- save ----------------------------------------------------------------------------------

    def save(self, step: int, state: Any, config_json: dict) -> None:
        """Starts saving `state` and `config_json` as `step`; returns once arrays are on host."""
        step = int(step)
        stale = [s for s in self._manager.all_steps() if s >= step]
        if stale:
            self._manager.wait_until_finished()
            for s in stale:
                warnings.warn(
                    f"replacing checkpoint step {s} in {self.directory} by a save of step {step}",
                    stacklevel=2,
                )
                self._manager.delete(s)
        names, leaves, _ = _flatten(state)
        # Copies now, so the caller may donate or change `state` while orbax writes in background.
        host = {
            n: np.array(x, copy=True) for n, x in zip(names, leaves, strict=True) if np.size(x) > 0
        }
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(host),
            config=ocp.args.JsonSave(config_json),
            layout=ocp.args.JsonSave(_layout(names, leaves)),
        )
        if not self._manager.save(step, args=args):
            raise RuntimeError(f"orbax did not save step {step} in {self.directory}")

    def wait(self) -> None:
        """Blocks until every started save is on disk."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()

    # -- restore -------------------------------------------------------------------------------

    def _read_json(self, step: int, item: str) -> dict:
        args = ocp.args.Composite(**{item: ocp.args.JsonRestore()})
        return self._manager.restore(step, args=args)[item]

    def _require_steps(self) -> list[int]:
        steps = self._complete_steps()
        if not steps:
            raise ValueError(f"no checkpoint found in {self.directory}")
        return steps

    def saved_config(self) -> dict:
        """The config JSON of the latest complete checkpoint whose config can be read: a damaged
        latest step falls back to the one before, as `restore` does."""
        steps = self._require_steps()
        _quiet_closed_loop_callbacks()
        for step, previous in zip(steps[:-1], steps[1:], strict=True):
            try:
                return self._read_json(step, "config")
            except Exception as e:  # noqa: BLE001 - damaged step: try the previous one
                warnings.warn(
                    f"could not read the config of checkpoint step {step} in {self.directory} "
                    f"({_short_error(e)}); falling back to step {previous}",
                    stacklevel=2,
                )
        try:
            return self._read_json(steps[-1], "config")
        except Exception as e:  # noqa: BLE001 - the oldest step too: nothing to resume from
            raise CheckpointError(
                f"no readable checkpoint config in {self.directory} (tried steps {steps}): "
                f"step {steps[-1]} ({_short_error(e)})"
            ) from e

    def _probe(self, step: int) -> None:
        """Reads the smallest array of `step`'s state: a damaged state (its OCDBT manifest cut
        short, say) fails here at once, where `restore` would fail after the run compiled."""
        layout = self._read_json(step, "layout")
        leaves = {}
        for name, (shape, dtype) in layout.items():
            try:
                leaves[name] = jax.ShapeDtypeStruct(tuple(shape), jnp.dtype(dtype))
            except TypeError:  # a dtype numpy does not name: not needed for the probe
                continue
        leaves = {n: x for n, x in leaves.items() if x.size > 0}
        if not leaves:
            return
        name = min(leaves, key=lambda n: leaves[n].size)
        item = ocp.args.PyTreeRestore(item={name: leaves[name]}, partial_restore=True)
        # A checkpointer of its own: the manager keeps the handler of its first restore.
        reader = ocp.Checkpointer(ocp.PyTreeCheckpointHandler())
        try:
            reader.restore(self.directory / str(step) / "state", args=item)
        finally:
            reader.close()

    def require_readable(self) -> None:
        """CheckpointError unless some complete step's state can be read (see `_probe`)."""
        if not supports_partial_restore():
            return
        steps = self._require_steps()
        _quiet_closed_loop_callbacks()
        failed = []
        for step in steps:
            try:
                self._probe(step)
                return
            except Exception as e:  # noqa: BLE001 - damaged step: try the previous one
                failed.append((step, e))
        raise CheckpointError(
            f"no checkpoint in {self.directory} could be restored (tried steps {steps}): "
            f"{_failures(failed[:1])}"
        ) from failed[0][1]

    def restore(self, template: Any, skip: Callable[[str], bool] | None = None) -> Any:
        """The latest checkpoint, in the structure, dtypes and shardings of `template`.

        `template` is a freshly initialized state of the same run (e.g. `Pretrainer.init`).
        Raises ValueError when the checkpoint's layout (leaf paths, shapes, dtypes) differs.
        `skip(leaf_name)`: leaves not read (their shapes may differ from the saved ones); they
        come back as zeros of the template's shape, e.g. a playback's tiny replay instead of the
        run's gigabytes (needs `supports_partial_restore()`).
        """
        steps = self._require_steps()
        names, leaves, treedef = _flatten(template)
        skipped = {n for n in names if skip is not None and skip(n)}
        if skipped and not supports_partial_restore():
            raise ValueError(f"this orbax-checkpoint ({ocp.__version__}) cannot skip leaves")
        expected = _layout(names, leaves)
        abstract = {
            n: jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=getattr(x, "sharding", None))
            for n, x in zip(names, leaves, strict=True)
            if np.size(x) > 0 and n not in skipped
        }
        _quiet_closed_loop_callbacks()
        failed: list[tuple[int, Exception]] = []  # said once, where a step is read or none is
        for step in steps:
            try:
                saved_layout = self._read_json(step, "layout")
                saved_layout = _unskipped(saved_layout, skipped)
                if saved_layout != _unskipped(expected, skipped):
                    # A different run or code version, not a damaged checkpoint: no fallback.
                    diff = _layout_diff(saved_layout, _unskipped(expected, skipped))
                    raise _LayoutMismatch(
                        f"checkpoint step {step} in {self.directory} does not match the "
                        f"state to restore into: {diff}"
                    )
                if skipped:  # read only the requested arrays (as numpy: put on device below)
                    item = ocp.args.PyTreeRestore(item=abstract, partial_restore=True)
                else:
                    item = ocp.args.StandardRestore(abstract)
                restored = self._manager.restore(step, args=ocp.args.Composite(state=item))
                restored = restored["state"]
            except _LayoutMismatch as e:
                raise ValueError(str(e)) from None
            except Exception as e:  # noqa: BLE001 - damaged step: try the previous one
                failed.append((step, e))
                continue
            out = []
            for n, x in zip(names, leaves, strict=True):
                if n not in abstract:  # zero-size or skipped: a fresh buffer (may be donated)
                    out.append(_fresh_empty(x))
                    continue
                r = restored[n]
                if not isinstance(r, jax.Array):  # a partial restore's numpy array
                    r = _on_device(r, getattr(x, "sharding", None))
                if tuple(r.shape) != tuple(np.shape(x)) or r.dtype != x.dtype:
                    raise ValueError(f"restored {n} has {r.shape} {r.dtype}, expected "
                                     f"{np.shape(x)} {x.dtype}")  # fmt: skip
                out.append(r)
            if failed:
                warnings.warn(
                    f"could not restore the checkpoint in {self.directory} at "
                    f"{_failures(failed)}; falling back to step {step}",
                    stacklevel=2,
                )
            self.restored_step = step
            return jax.tree_util.tree_unflatten(treedef, out)
        raise CheckpointError(
            f"no checkpoint in {self.directory} could be restored (tried steps {steps}): "
            f"{_failures(failed[:1])}"
        ) from failed[0][1]

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _LayoutMismatch(Exception):
    pass


class CheckpointError(OSError):
    """No checkpoint on disk could be read (each step's files damaged)."""


def _short_error(e: Exception) -> str:
    """The error without tensorstore's spec dumps (tens of lines of JSON per leaf)."""
    text = str(e).split(" [tensorstore_spec", 1)[0].strip()
    text = " ".join(text.split())
    return f"{type(e).__name__}: {text[:400]}{'...' if len(text) > 400 else ''}"


def _failures(failed: list[tuple[int, Exception]]) -> str:
    return "; ".join(f"step {step} ({_short_error(e)})" for step, e in failed)


def _is_closed_loop_callback(unraisable) -> bool:
    """A tensorstore read that ended after orbax closed the event loop of a failed restore."""
    if unraisable.exc_type is not RuntimeError or str(unraisable.exc_value) != (
        "Event loop is closed"
    ):
        return False
    tb, names = unraisable.exc_traceback, set()
    while tb is not None:
        names.add(tb.tb_frame.f_code.co_name)
        tb = tb.tb_next
    return "call_soon_threadsafe" in names


def _quiet_closed_loop_callbacks() -> None:
    """Drops those callbacks' errors (one traceback per leaf left unread, printed from
    tensorstore's threads); every other unraisable exception goes to the hook as before."""
    previous = sys.unraisablehook
    if getattr(previous, "_hsdjax_quiet", False):
        return

    def hook(unraisable):
        if not _is_closed_loop_callback(unraisable):
            previous(unraisable)

    hook._hsdjax_quiet = True
    sys.unraisablehook = hook


def supports_partial_restore() -> bool:
    """Whether this orbax-checkpoint can read a subset of a checkpoint's arrays."""
    fields = getattr(ocp.args.PyTreeRestore, "__dataclass_fields__", {})
    return "partial_restore" in fields


def _unskipped(layout: dict, skipped: set[str]) -> dict:
    """The layout with skipped leaves' shapes left out (their names must still match)."""
    return {n: (None if n in skipped else v) for n, v in layout.items()}


def _on_device(x: np.ndarray, sharding: Any) -> jax.Array:
    return jax.device_put(x, sharding) if sharding is not None else jnp.asarray(x)


def _fresh_empty(x: Any) -> jax.Array:
    empty = np.zeros(np.shape(x), x.dtype)
    sharding = getattr(x, "sharding", None)
    return jax.device_put(empty, sharding) if sharding is not None else jnp.asarray(empty)


# What a run writes into its directory (besides logs): one of these there means a run is in it.
RUN_FILES = ("config.json", "metrics.jsonl", "checkpoints")
# Everything a run (and `hsdjax plot`'s default) writes there; any other entry is the user's.
RUN_OUTPUTS = (
    *RUN_FILES, "tb", "evaluations.jsonl", "final_evaluation.json", "skill", "curves.png",
    "curves.json", "metrics.jsonl.tmp", "evaluations.jsonl.tmp",
)  # fmt: skip


def has_checkpoint(run_dir: str | Path) -> bool:
    """Whether `run_dir/checkpoints` holds a step, without creating anything."""
    ckpt = Path(run_dir) / "checkpoints"
    return ckpt.is_dir() and any(p.name.isdigit() for p in ckpt.iterdir())


def _listing(names: list[str], limit: int = 6) -> str:
    more = f" and {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def run_entries(run_dir: str | Path) -> tuple[list[str], list[str]]:
    """(the entries of `run_dir` a run writes, the others), sorted; ([], []) if it is absent."""
    out = Path(run_dir)
    names = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    return [n for n in names if n in RUN_OUTPUTS], [n for n in names if n not in RUN_OUTPUTS]


def remove_run_outputs(run_dir: str | Path) -> list[str]:
    """Deletes what a run wrote into `run_dir` (not the user's files; the directory only if
    nothing else is left in it); returns the user's entries that were left."""
    out = Path(run_dir)
    ours, theirs = run_entries(out)
    for name in ours:
        path = out / name
        shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
    if out.is_dir() and not theirs:
        out.rmdir()
    return theirs


def _start_again(out: Path, ours: list[str], theirs: list[str]) -> str:
    """How to clear a run that cannot be resumed, never deleting files it did not write."""
    if not theirs:
        return f"delete {out} to start it again"
    return (f"delete its files in {out} ({', '.join(ours)}) to start it again, keeping the "
            f"others, which hsdjax did not write ({_listing(theirs)})")  # fmt: skip


def check_run_dir(run_dir: str | Path | None, resume: bool) -> None:
    """Before anything is built: `--resume` needs a checkpoint in `run_dir`, and a new run needs
    a directory that holds no run yet (appending to another run's metrics would mix the two) and
    nothing else either (a run would write its files among the user's)."""
    if run_dir is None:
        if resume:
            raise ValueError("--resume: no checkpoint found without a run directory")
        return
    out = Path(run_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a directory")
    saved = has_checkpoint(out)
    # An empty checkpoints/ (a run stopped before its first save, by an older version) holds
    # nothing to resume, so it does not block a new run either.
    held = [name for name in RUN_FILES if (out / name).exists()
            and (name != "checkpoints" or saved)]  # fmt: skip
    ours, theirs = run_entries(out)
    stopped_early = (f"the run in {out} stopped before its first checkpoint, so there is nothing "
                     f"to resume: {_start_again(out, ours, theirs)} (--checkpoint-every N saves "
                     "during a run)")  # fmt: skip
    if resume:
        if not saved:
            raise ValueError(f"--resume: {stopped_early}" if held
                             else f"--resume: no checkpoint found under {out}")  # fmt: skip
        return
    if not held and theirs:
        raise ValueError(
            f"--out {out} is not empty and holds no hsdjax run ({_listing(ours + theirs)}): "
            "choose a new or empty directory"
        )
    if held and not saved:
        files = ", ".join(held)
        raise ValueError(f"{out} already holds files of a run ({files}): {stopped_early}, or "
                         "choose another --out")  # fmt: skip
    if held:
        raise ValueError(
            f"{out} already holds a run ({', '.join(held)}): pass --resume to continue it, or "
            "choose another --out"
        )


def config_changes(saved: dict, current: dict, may_change: tuple[str, ...] = ()) -> list[str]:
    """The fields in which a checkpoint's config JSON and the current config differ, compared as
    JSON (tuples are lists), dotted inside nested configs ("run.batch_size"); `may_change` names
    fields that are not compared, dotted alike ("run.iterations")."""
    saved, current = json.loads(json.dumps(saved)), json.loads(json.dumps(current, default=str))
    for path in may_change:
        *parents, leaf = path.split(".")
        for d in (saved, current):
            for p in parents:
                d = d.get(p, {})
            d.pop(leaf, None)

    def diff(a: dict, b: dict, prefix: str) -> list[str]:
        out = []
        for k in sorted(a.keys() | b.keys()):
            if isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
                out += diff(a[k], b[k], f"{prefix}{k}.")
            elif a.get(k) != b.get(k):
                out.append(prefix + k)
        return out

    return diff(saved, current, "")


class RunComplete(ValueError):
    """`--resume` of a run whose checkpoint is already at its last iteration."""


def _run_kind(config_json: dict) -> str:
    """What a run's config JSON describes."""
    if "method" in config_json:
        return f"a task run ({config_json.get('method')} on {config_json.get('task')})"
    return "a skill pre-training run"


def _other_kind(saved: dict, run_dir: Path) -> str:
    """--resume with the other command: what the directory holds and what continues it."""
    if "method" in saved:
        go_on = f"`hsdjax train ... --resume --out {run_dir}` continues it"
    else:
        go_on = (f"`hsdjax pretrain ... --resume --out {run_dir}` continues it, and "
                 f"`hsdjax train --skills {run_dir}` trains with its skill")  # fmt: skip
    other = "a skill pre-training run" if "method" in saved else "a task run"
    return f"--resume: {run_dir} holds {_run_kind(saved)}, not {other}: {go_on}"


def last_checkpoint(run_dir: str | Path) -> int | None:
    """The newest step in `run_dir/checkpoints` with all its items, read from the directory
    names alone (no orbax manager: for messages, e.g. after an interrupt)."""
    ckpt = Path(run_dir) / "checkpoints"
    names = [p.name for p in ckpt.iterdir()] if ckpt.is_dir() else []
    for step in sorted((int(n) for n in names if n.isdigit()), reverse=True):
        items = [ckpt / str(step) / item for item in _ITEMS]
        if all(d.is_dir() and any(d.iterdir()) for d in items):
            return step
    return None


def resume_advice(run_dir: str | Path) -> str:
    """What a run stopped now (interrupted, say) leaves: its last checkpoint and how to go on."""
    out = Path(run_dir)
    step = last_checkpoint(out)
    if step is not None:
        return f"the last checkpoint in {out} is iteration {step}: --resume continues from it"
    ours, theirs = run_entries(out)
    if not any((out / name).exists() for name in RUN_FILES if name != "checkpoints"):
        return f"nothing was written to {out} yet: the same command starts it again"
    return f"no checkpoint in {out} yet, so nothing to resume: {_start_again(out, ours, theirs)}"


def check_resume(
    ckpt: Checkpointer, config_json: dict, may_change: tuple[str, ...], iterations: int
) -> dict:
    """Refuses, before anything compiles, a --resume with no checkpoint, with a configuration
    other than the checkpoint's (but for `may_change`), with fewer `iterations` than the
    checkpoint already has (it would train nothing and rewrite config.json to say less), or
    whose every checkpoint is unreadable; `ckpt` is closed when it refuses. Returns the
    checkpoint's saved config."""
    try:
        return _checked_resume(ckpt, config_json, may_change, iterations)
    except BaseException:  # whatever refuses the resume, the checkpoint's files are released
        ckpt.close()
        raise


def _checked_resume(
    ckpt: Checkpointer, config_json: dict, may_change: tuple[str, ...], iterations: int
) -> dict:
    step = ckpt.latest_step()
    saved = {} if step is None else ckpt.saved_config()
    run_dir = ckpt.directory.parent
    if step is None:
        raise ValueError(f"--resume: no complete checkpoint under {run_dir}")
    if ("method" in saved) != ("method" in config_json):  # the other command's run
        raise ValueError(_other_kind(saved, run_dir))
    if diff := config_changes(saved, config_json, may_change):
        raise ValueError(f"--resume with a different configuration (fields {diff})")
    if step > iterations:
        raise ValueError(
            f"--resume: {run_dir} is already at iteration {step}, past "
            f"--iterations {iterations}: nothing to train (a larger --iterations continues it)"
        )
    if step == iterations:
        raise RunComplete(
            f"{run_dir} is complete: its checkpoint is at iteration {step} of {iterations}, "
            "so there is nothing to train and its files are left as they are (a larger "
            "--iterations continues it)"
        )
    ckpt.require_readable()  # before the run compiles for a restore that cannot succeed
    return saved
