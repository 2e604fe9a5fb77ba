"""What a refresh started through the Prefect API may not switch on.

``sources.trusted_pickle: true`` unpickles the logs with every global allowed, so any log can run code as the user.
A served or deployed refresh takes its parameters through the Prefect API, where a run's parameters can be set for
that run alone; such a run may not lift the restriction. The user who trusts those logs runs the refresh by hand.
"""

from __future__ import annotations

from clap.errors import ClapError
from clap.refresh.config import RefreshConfig


def refuse_trusted_pickle(cfg: RefreshConfig, started_by: str) -> None:
    """Refuse ``cfg`` when it trusts pickles; ``started_by`` names the deployment or command, for the message."""
    if cfg.sources.trusted_pickle:
        raise ClapError(f"sources.trusted_pickle: true is refused in {started_by}: its parameters come through the "
                        "Prefect API, and a trusted pickle runs any code a log names; run the refresh by hand "
                        "(`clap refresh --config FILE`) where you have chosen to trust those logs")
