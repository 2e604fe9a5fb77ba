"""``clap v2x``: the service vehicles reach (serve), its tokens (token create|list|revoke)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

import typer

from clap.errors import ClapError
from clap_cli.console import cli_errors, out

app = typer.Typer()
v2x_app = typer.Typer(help="The V2X service: vehicles look up their roadblock, fetch its prompt pair and upload "
                           "traces (docs/v2x.md).", no_args_is_help=True)
token_app = typer.Typer(help="Bearer tokens of the service, one per vehicle or fleet, stored hashed.",
                        no_args_is_help=True)
v2x_app.add_typer(token_app, name="token")
app.add_typer(v2x_app, name="v2x")

CatalogOpt = typer.Option(None, "--catalog", help="The catalog whose prompt registry is served (with --roadblocks).")
ConfigOpt = typer.Option(None, "--config", help="A refresh.yaml: its catalog and its roadblock strategy and file "
                                                "(flags given beside it win).")
TokensOpt = typer.Option(None, "--tokens", help="The token file (default: CATALOG/v2x/tokens.json).")


def _spec(config: Path | None, catalog: str | None, roadblocks: Path | None, strategy: str | None,
          inbox: Path | None, tokens: Path | None, settings):
    from clap.v2x.spec import ServiceSpec, default_tokens

    chosen_strategy, chosen_file, chosen_inbox = strategy, roadblocks, inbox
    if config is not None:
        from clap.refresh.config import load

        record = load(config)
        catalog = catalog or record.catalog
        chosen_strategy = chosen_strategy or record.roadblocks.strategy
        chosen_file = chosen_file or (Path(record.roadblocks.file) if record.roadblocks.file else None)
    if catalog is None:
        raise ClapError("give --config refresh.yaml, or --catalog URI with --roadblocks FILE")
    chosen_strategy = chosen_strategy or "geofence"
    if chosen_strategy == "navsim-route":
        raise ClapError("the navsim-route strategy keys roadblocks on a scene's route, which a vehicle's pose does "
                        "not have: serve with a geofence or a trace-cluster model (--roadblocks FILE)")
    if chosen_file is None:
        raise ClapError(f"the {chosen_strategy} strategy needs its file: --roadblocks FILE")
    return ServiceSpec(str(catalog), chosen_strategy, str(chosen_file.resolve()),
                       str((tokens or Path(default_tokens(str(catalog)))).resolve()),
                       str(chosen_inbox.resolve()) if chosen_inbox else None, settings)


@v2x_app.command("serve")
@cli_errors
def serve(config: Optional[Path] = ConfigOpt, catalog: Optional[str] = CatalogOpt,
          roadblocks: Optional[Path] = typer.Option(None, "--roadblocks", help="The geofence GeoJSON (or the "
                                                    "trace-cluster model) ingestion assigned roadblocks with."),
          strategy: Optional[str] = typer.Option(None, "--strategy", help="geofence (default) or trace-cluster."),
          inbox: Optional[Path] = typer.Option(None, "--inbox", help="Where accepted traces go: a NAVSIM folder "
                                               "(split trainval). Without one, uploads are refused."),
          tokens: Optional[Path] = TokensOpt,
          host: str = typer.Option("127.0.0.1", "--host", help="Address to listen on (0.0.0.0: every interface; "
                                   "behind a TLS proxy, keep 127.0.0.1)."),
          port: int = typer.Option(8470, "--port"),
          workers: int = typer.Option(1, "--workers", help="Worker processes (each serves every route)."),
          ssl_certfile: Optional[Path] = typer.Option(None, "--ssl-certfile", help="TLS certificate (PEM)."),
          ssl_keyfile: Optional[Path] = typer.Option(None, "--ssl-keyfile", help="Its private key (PEM)."),
          rate: float = typer.Option(200.0, "--rate", help="Requests a second each token may make, sustained."),
          burst: int = typer.Option(400, "--burst", help="... and at once."),
          max_upload_mb: float = typer.Option(64.0, "--max-upload-mb", help="The largest upload accepted.")) -> None:
    """Serve the catalog's current prompt pairs, roadblock lookups and the trace inbox over HTTP(S)."""
    import logging

    import uvicorn

    from clap.v2x.service import ServiceSettings
    from clap.v2x.spec import ENV, make_app, settle

    if (ssl_certfile is None) != (ssl_keyfile is None):
        raise ClapError("TLS needs both --ssl-certfile and --ssl-keyfile")
    for path in (ssl_certfile, ssl_keyfile):
        if path is not None and not path.is_file():
            raise ClapError(f"{path} is not a file")
    if workers < 1:
        raise ClapError("--workers must be at least 1")
    settings = ServiceSettings(requests_per_s=rate, burst=burst, max_upload_bytes=int(max_upload_mb * (1 << 20)),
                               upload_processes=1)
    spec = _spec(config, catalog, roadblocks, strategy, inbox, tokens, settings)
    if not Path(spec.tokens).is_file():
        raise ClapError(f"no token file at {spec.tokens}: make a token first (`clap v2x token create NAME "
                        f"--scope prompts:read --tokens {spec.tokens}`)")
    app_or_name = make_app(spec)  # checks the catalog, the map and the tokens before a port is opened
    os.environ[ENV] = spec.to_json()
    if workers > 1:
        app_or_name = "clap.v2x.spec:from_environment"  # each worker builds its own; this one was only the check
    else:
        app_or_name = settle(app_or_name)
    # one line per refusal (clap.v2x) with its time; uvicorn's access log stays off: a fleet's every request
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    scheme = "https" if ssl_certfile else "http"
    out.print(f"serving {spec.catalog} on {scheme}://{host}:{port} ({workers} worker(s)); tokens {spec.tokens}; "
              f"inbox {spec.inbox or 'none (uploads refused)'}", highlight=False, soft_wrap=True)
    uvicorn.run(app_or_name, host=host, port=port, workers=workers, factory=workers > 1, log_level="warning",
                ssl_certfile=str(ssl_certfile) if ssl_certfile else None,
                ssl_keyfile=str(ssl_keyfile) if ssl_keyfile else None, access_log=False)


def _store(catalog: str | None, tokens: Path | None):
    from clap.v2x.spec import default_tokens
    from clap.v2x.tokens import TokenStore

    if tokens is None and catalog is None:
        raise ClapError("give --catalog URI (its token file) or --tokens FILE")
    return TokenStore(tokens or default_tokens(catalog))


@token_app.command("create")
@cli_errors
def token_create(name: str = typer.Argument(..., help="The vehicle or fleet the token is for."),
                 scope: list[str] = typer.Option(..., "--scope", help="prompts:read, traces:write or admin "
                                                 "(repeat for several)."),
                 catalog: Optional[str] = CatalogOpt, tokens: Optional[Path] = TokensOpt) -> None:
    """Make a token; it is printed once, here, and stored only as a hash."""
    record, token = _store(catalog, tokens).create(name, scope)
    out.print(f"token {record.token_id} for {record.name} ({', '.join(record.scopes)}); give it to the vehicle, it "
              "is not shown again:", highlight=False)
    print(token)


@token_app.command("list")
@cli_errors
def token_list(catalog: Optional[str] = CatalogOpt, tokens: Optional[Path] = TokensOpt,
               as_json: bool = typer.Option(False, "--json")) -> None:
    """Every token's id, name, scopes and dates (never a secret or its hash)."""
    records = [r.public() for r in _store(catalog, tokens).records().values()]
    if as_json:
        print(json.dumps(records))
        return
    if not records:
        out.print("no tokens")
    for r in records:
        state = f"revoked {r['revoked_at']}" if r["revoked_at"] else "active"
        out.print(f"{r['token_id']}  {r['name']}  {','.join(r['scopes'])}  created {r['created_at']}  {state}",
                  highlight=False)


@token_app.command("revoke")
@cli_errors
def token_revoke(token_id: str = typer.Argument(..., help="The id `clap v2x token list` shows."),
                 catalog: Optional[str] = CatalogOpt, tokens: Optional[Path] = TokensOpt) -> None:
    """Revoke a token: the service refuses it from its next request on."""
    record = _store(catalog, tokens).revoke(token_id)
    out.print(f"token {record.token_id} ({record.name}) revoked at {record.revoked_at}", highlight=False)


@v2x_app.command("drive")
@cli_errors
def drive(world: Path = typer.Option(..., "--world", help="The vehicle's logs: a NAVSIM folder (a synthetic world)."),
          split: str = typer.Option("test", "--split"),
          service: str = typer.Option(..., "--service", help="The service's base URL (https://HOST:PORT)."),
          token: str = typer.Option(..., "--token", envvar="CLAP_V2X_TOKEN", help="A prompts:read token (or the "
                                    "CLAP_V2X_TOKEN variable, which keeps it out of the process list)."),
          catalog: str = typer.Option(..., "--catalog", help="Where the vehicle's frozen planner is stored (its "
                                      "newest planner, or --backbone's)."),
          backbone: Optional[str] = typer.Option(None, "--backbone", help="The planner's hash (a prefix is enough)."),
          output: Optional[Path] = typer.Option(None, "--out", help="Per-frame predictions (Parquet; default "
                                                "WORLD/drive-SPLIT.parquet)."),
          cache: Optional[Path] = typer.Option(None, "--cache", help="The vehicle's pair cache (default: beside "
                                               "--out)."),
          ca_file: Optional[Path] = typer.Option(None, "--ca-file", help="The CA certificate that signed the "
                                                 "service's (a self-signed one, say).")) -> None:
    """Replay a split as a vehicle: lookup -> fetch -> apply -> predict per frame, through the service."""
    import ssl

    from clap.catalog import Catalog
    from clap.planner.artifacts import latest_planner
    from clap.planner.loading import load_backbone
    from clap.v2x.client import V2XClient
    from clap.v2x.drive import drive_split

    cat = Catalog(catalog)
    ref = latest_planner(cat, backbone)
    output = output or world / f"drive-{split}.parquet"
    verify = ssl.create_default_context(cafile=str(ca_file)) if ca_file else True
    with V2XClient(service, token, ref.backbone_hash, cache or output.with_suffix(".cache"), verify=verify) as car:
        table, summary = drive_split(world, split, car, load_backbone(cat, ref))
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.with_name(f".{output.name}.tmp")
    table.to_parquet(tmp, index=False)
    os.replace(tmp, output)
    bare = ", ".join(f"{n} {why}" for why, n in sorted(summary.bare.items())) or "none"
    out.print(f"drove {summary.frames:,} frames of {split} with planner {ref.backbone_hash}: {summary.with_pair:,} "
              f"with a fetched pair, bare planner on the rest ({bare}); {summary.fetches} roadblock entries, "
              f"{summary.revalidated} answered 304; mean ADE {table.ade.mean():.3f} m; wrote {output}",
              highlight=False, soft_wrap=True)
