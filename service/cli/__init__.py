"""The ``hilserve`` command line, one module per audience:

- :mod:`.local` (a user's own machine): ``tasks``, ``demos record``, ``train``, ``eval``;
- :mod:`.run`: ``run``, one job's processes on this machine without the service;
- :mod:`.processes` (what a job runs, also started by hand on other machines): ``robot``,
  ``actor``, ``learner``, ``record``, ``human``, ``teleop``;
- :mod:`.logs`: ``replay``, ``logs export``, ``logs verify``;
- :mod:`.serve` (the service): ``serve``, ``demo``;
- :mod:`.client` (the service's HTTP client): ``jobs ...``, ``datasets ...``.

Each command only wires library functions together and imports them when it runs, so a
process command loads neither the REST service nor the HTTP client.
"""

# The order of these imports is the order of the commands in `hilserve --help`.
from service.cli import local, run, processes, logs, serve, client  # noqa: F401, I001
from service.cli.common import app

__all__ = ["app"]
