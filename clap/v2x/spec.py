"""What one V2X service serves, as a record that crosses a process boundary: uvicorn's worker processes import the
app by name (``clap.v2x.spec:from_environment``) and rebuild it from this record, passed as JSON in the
environment."""

from __future__ import annotations

import gc
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.navsim.roadblocks import make_strategy
from clap.v2x.service import ServiceSettings, build_app
from clap.v2x.tokens import TokenStore
from clap.v2x.uploads import UploadSettings

ENV = "CLAP_V2X_SERVICE"


@dataclass(frozen=True, slots=True)
class ServiceSpec:
    catalog: str  # root: a folder or an object-store URI
    strategy: str  # how a pose finds its roadblock: the ingestion's strategy ...
    roadblocks: str | None  # ... and its file (the geofence, or the trace-cluster model)
    tokens: str  # the token file (clap.v2x.tokens)
    inbox: str | None = None  # where accepted traces go (None: the service takes none)
    settings: ServiceSettings = field(default_factory=ServiceSettings)

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> "ServiceSpec":
        doc = json.loads(text)
        settings = doc.pop("settings")
        upload = UploadSettings(**settings.pop("upload"))
        return cls(**doc, settings=ServiceSettings(**settings, upload=upload))


def default_tokens(catalog: str) -> str:
    """A local catalog's token file: beside its tables, in a folder of its own."""
    if "://" in catalog and not catalog.startswith("file://"):
        raise ClapError(f"catalog {catalog} is on an object store: give --tokens FILE, a local path (the token file "
                        "is rewritten under a file lock)")
    return str(Path(catalog.removeprefix("file://")) / "v2x" / "tokens.json")


def make_app(spec: ServiceSpec):
    catalog = Catalog(spec.catalog)
    if catalog.version("prompt_registry") is None and catalog.version("frames") is None:
        raise ClapError(f"{spec.catalog} holds neither frames nor a prompt registry: not a clap catalog, or an "
                        "empty one")
    return build_app(catalog, make_strategy(spec.strategy, spec.roadblocks), TokenStore(spec.tokens), spec.inbox,
                     spec.settings)


def settle(app):
    """``app``, with everything built so far frozen out of the garbage collector: the roadblock map's and the
    registry's objects live as long as the process, and a full collection walking them stalls every request in
    flight (a lookup's p99 at 3,000 requests/s: 130 ms, 17 ms frozen; docs/benchmarks.md). Only for the app a process
    serves: a frozen app that is dropped is never freed."""
    gc.collect()
    gc.freeze()
    return app


def from_environment():
    """The app of the spec in ``CLAP_V2X_SERVICE``: what each uvicorn worker process imports."""
    text = os.environ.get(ENV)
    if not text:
        raise ClapError(f"{ENV} is not set: start the service with `clap v2x serve`")
    return settle(make_app(ServiceSpec.from_json(text)))
