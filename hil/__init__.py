"""Transport and orchestration: CAN buses, frames, MAVLink, the controller process, the runner, the CLI."""

# the controller's ground-station link unless told otherwise: where QGroundControl and MAVProxy listen
GCS_DEFAULT = "udpout:127.0.0.1:14550"
# the named CAN channel `ddmr-hil controller` and `ddmr-hil plant` meet on by default (hil.canbus.spec
# parses it; a run uses a fresh channel of its own: hil.scenario.DEFAULT_BUS)
STANDALONE_BUS = "socket:ddmr0"


def package_version() -> str:
    """The installed ddmr-hil version (recorded in logs, told to ground stations); "0.0.0"
    when run from a source tree that is not installed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ddmr-hil")
    except PackageNotFoundError:
        return "0.0.0"
