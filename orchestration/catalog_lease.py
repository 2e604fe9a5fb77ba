"""A flow that writes a catalog holds that catalog's lease while it runs (clap.lease), so `clap label` or `clap
augment` started beside a refresh refuses as a second refresh does. Inside a refresh the stage flows take the
lease again in the same process, which the lease allows."""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable

from prefect.runtime import flow_run

from clap.catalog import Catalog
from clap.lease import hold


def holds_catalog(argument: str = "catalog_root") -> Callable:
    """Wrap a flow function (beneath ``@flow``) so it holds the lease of the catalog its ``argument`` names."""

    def wrap(fn: Callable) -> Callable:
        signature = inspect.signature(fn)

        @functools.wraps(fn)
        def run(*args, **kwargs):
            bound = signature.bind(*args, **kwargs)
            bound.apply_defaults()
            with hold(Catalog(bound.arguments[argument]), f"{fn.__name__} run {flow_run.id} ({flow_run.name})"):
                return fn(*args, **kwargs)

        return run

    return wrap
