"""``python -m sb3_metashape`` and the ``sb3-metashape`` console script."""

from __future__ import annotations

import sys


def main() -> None:
    """Run the command line (:func:`sb3_metashape.experiments.cli.main`) and exit with its status."""
    from sb3_metashape.experiments.cli import main as cli_main

    sys.exit(cli_main())


if __name__ == "__main__":
    main()
