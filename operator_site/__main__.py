"""``tp-operator``: the operator station.

What it will listen on (the console's ``[operator.ui] bind``, the web viewer's
ports) is checked before anything starts: one taken is one line and exit
status 2, with no session opened and no run folder made.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import ipaddress
import logging
import sys
from collections.abc import Sequence

from operator_site.names import check_names
from operator_site.web_viewer import WebViewer, probe
from tp_common.cli import StopFlag, run_main
from tp_common.config import ConfigError, RunConfig, check_operator_start

log = logging.getLogger("tp-operator")


def _args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--viewer",
        default="none",
        metavar="none|spawn|web|URL",
        help="also stream the display live: spawn a rerun viewer, serve the web viewer "
        "(its address is printed), or connect to a viewer at a gRPC URL such as "
        "rerun+http://127.0.0.1:9876/proxy (default: the .rrd file only)",
    )
    web = parser.add_argument_group("the web viewer (--viewer web)")
    web.add_argument(
        "--viewer-bind",
        metavar="ADDRESS",
        help="the IP address its page and its gRPC server listen on (default: 127.0.0.1; "
        "neither has a token: whoever reaches another address sees the run)",
    )
    web.add_argument(
        "--viewer-web-port", type=int, metavar="PORT", help="its page (default 9090; 0: free)"
    )
    web.add_argument(
        "--viewer-grpc-port",
        type=int,
        metavar="PORT",
        help="its gRPC server (default 9876; 0: free)",
    )
    parser.add_argument(
        "--ui",
        choices=("web", "none"),
        help="serve the browser console (its address is printed), or not; "
        'overrides [operator.ui] enabled (source = "web" needs it)',
    )


def with_ui(cfg: RunConfig, ui: str | None) -> RunConfig:
    """``cfg`` with the console turned on or off by ``--ui`` (``None``: as configured).

    Raises
    ------
    ConfigError
        When the console is turned off but the source is the console.
    """
    if ui is None:
        return cfg
    op = cfg.operator
    if ui == "none" and op.source == "web":
        raise ConfigError("operator.source", op.source, "drives from the console, which --ui none "
                          "turns off")  # fmt: skip
    ui_cfg = dataclasses.replace(op.ui, enabled=ui == "web")
    return dataclasses.replace(cfg, operator=dataclasses.replace(op, ui=ui_cfg))


def viewer_of(args: argparse.Namespace) -> str | WebViewer:
    """The viewer ``--viewer`` and the web viewer's flags ask for (a web viewer's
    ports not checked yet).

    Raises
    ------
    ConfigError
        Naming the flag: a web viewer's flag without ``--viewer web``, an address
        that is not an IP address, a port out of range.
    """
    flags = {"--viewer-bind": args.viewer_bind, "--viewer-web-port": args.viewer_web_port,
             "--viewer-grpc-port": args.viewer_grpc_port}  # fmt: skip
    given = {k: v for k, v in flags.items() if v is not None}
    if args.viewer != "web":
        if given:
            flag, value = next(iter(given.items()))
            raise ConfigError(flag, value, "is for --viewer web")
        return str(args.viewer)
    host = given.get("--viewer-bind", WebViewer.host)
    try:
        ipaddress.ip_address(host)
    except ValueError:
        raise ConfigError("--viewer-bind", host, "must be an IP address") from None
    for flag in ("--viewer-web-port", "--viewer-grpc-port"):
        if not 0 <= given.get(flag, 0) <= 65535:
            raise ConfigError(flag, given[flag], "must be from 0 to 65535 (0: a free port)")
    return WebViewer(
        host,
        given.get("--viewer-web-port", WebViewer.web_port),
        given.get("--viewer-grpc-port", WebViewer.grpc_port),
    )


def check_listen(cfg: RunConfig, viewer: str | WebViewer) -> str | WebViewer:
    """Check that the console and the web viewer can listen where they will; the
    viewer with its free ports chosen.

    Raises
    ------
    ConfigError
        Naming the key or flag of the first address that cannot be listened on.
    """
    ui = cfg.operator.ui
    if cfg.operator.console:
        with contextlib.ExitStack() as held:
            try:
                probe(held, ui.host, ui.port)
            except OSError as exc:
                why = f"cannot listen ({exc.strerror or exc})"
                raise ConfigError("operator.ui.bind", ui.bind, why) from None
    if not isinstance(viewer, WebViewer):
        return viewer
    if cfg.operator.console and ui.port:
        for flag, port in (("--viewer-web-port", viewer.web_port),
                           ("--viewer-grpc-port", viewer.grpc_port)):  # fmt: skip
            if port == ui.port:
                raise ConfigError(flag, port, f"is the console's port ([operator.ui] bind "
                                  f"= {ui.bind!r})")  # fmt: skip
    viewer = viewer.checked()
    if not viewer.loopback:
        log.warning(
            "web viewer: listening on %s (ports %d and %d), not on loopback: it has no token, "
            "whoever reaches it sees the run", viewer.host, viewer.web_port, viewer.grpc_port,
        )  # fmt: skip
    return viewer


def _work(cfg: RunConfig, args: argparse.Namespace, stop: StopFlag) -> int:
    check_operator_start(cfg)  # before pybullet's import prints its banner
    check_names(cfg)  # the loader knows no estimator, source or display names
    from operator_site.node import run_operator  # rerun and filters load only when running

    cfg = with_ui(cfg, args.ui)
    viewer = check_listen(cfg, viewer_of(args))
    return run_operator(cfg, stop, viewer=viewer)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``tp-operator``."""
    return run_main("tp-operator", "Drive the robot through the delayed link.", _work, argv, _args)


if __name__ == "__main__":
    sys.exit(main())
