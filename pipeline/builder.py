"""``posable build``: run every stage on a session, in order, incrementally.

Each stage lives in ``pipeline/stages/<stage>.py`` and exposes ``NAME`` and
``run(context) -> StageReport``. A stage reads only the layers of the stages before it and
writes only its own, atomically, stamped with its provenance; it skips work whose stamp
already matches, so a rerun after a crash resumes and a rerun after no change does nothing.
"""

from __future__ import annotations

import importlib
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.asset import (
    AssetLayout,
    asset_lock,
    checked_layout,
    checked_output_folder,
    init_asset,
    is_asset_folder,
    record_timings,
)
from pipeline.executor import Executor, make_executor
from pipeline.session import Session, load_session

STAGE_MODULES: tuple[str, ...] = ("ingest", "markers", "solve", "template", "displace", "compose")
"""Stages in the order they run."""
_LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class StageContext:
    """What a stage gets: the asset layout, the validated session and the per-item executor."""

    layout: AssetLayout
    session: Session
    executor: Executor


@dataclass(frozen=True)
class StageReport:
    """What a stage did: ``status`` is ``ran`` or ``skipped``; ``summary`` one human line; ``seconds`` its wall time.

    Wall-clock figures (``seconds``, and those in ``details`` named ``seconds`` or ``*_seconds``, such as the solve's
    minimiser time) stay here and in ``posable.json`` (:func:`pipeline.asset.record_timings`), never in a layer.
    """

    stage: str
    status: str
    summary: str
    seconds: float = 0.0
    details: dict | None = None


def run_stage(name: str, context: StageContext, config: Any = None) -> StageReport:
    """Run one stage by name (with its own config object, or its defaults) and time it.

    The stage runs with one BLAS thread: OpenBLAS sums a product in an order that depends on its thread count,
    so the same markers solved with one or two threads differ in the last bits, and every layer downstream with
    them (same input, same bytes: docs/design.md, "Conventions"). The stages' dense
    algebra is small (a few hundred unknowns; as fast on one thread) and their parallelism is across items.
    """
    from threadpoolctl import threadpool_limits

    module = importlib.import_module(f"pipeline.stages.{name}")
    _LOG.info("%s: started on %s", name, context.layout.root)
    started = time.perf_counter()
    with threadpool_limits(limits=1, user_api="blas"):
        report: StageReport = module.run(context) if config is None else module.run(context, config)
    seconds = time.perf_counter() - started
    _LOG.info("%s: %s in %.1f s: %s", name, report.status, seconds, report.summary)
    return StageReport(report.stage, report.status, report.summary, seconds, report.details)


def build(session_dir: str | Path, asset_dir: str | Path, workers: int | str | None = 1, wait: bool = False,
          stages: tuple[str, ...] = STAGE_MODULES, configs: Mapping[str, Any] | None = None,
          force: bool = False) -> list[StageReport]:
    """Validate the session, bind the asset folder to it, and run ``stages`` under the asset lock.

    ``configs`` maps a stage name to its config object (e.g. ``{"solve": SolveConfig(method="lbfgsb")}``);
    stages not named use their defaults. ``asset_dir`` must be new, empty or an asset; a folder of other files is
    refused unless ``force``.
    """
    session = load_session(session_dir)
    checked_output_folder(asset_dir, is_asset_folder, "a posable asset", force)
    layout = checked_layout(asset_dir, session.root)
    holder = "posable build" if tuple(stages) == STAGE_MODULES else f"posable {' '.join(stages)}"
    configs = configs or {}
    # The lock first: posable.json is written under it too, and a holder's clean-up of stale temporary
    # files must never meet another run's live one.
    with asset_lock(layout, wait=wait, holder=holder):
        context = StageContext(init_asset(layout.root, session.root), session, make_executor(workers))
        reports = []
        for name in stages:
            report = run_stage(name, context, configs.get(name))
            if report.status == "ran":  # wall-clock figures go to posable.json, never into a layer
                record_timings(context.layout, name, report.seconds, report.details)
            reports.append(report)
        return reports
