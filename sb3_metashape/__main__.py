"""``python -m sb3_metashape`` and the ``sb3-metashape`` console script."""

from __future__ import annotations

import sys


def main() -> None:
    """Run the command line (:func:`sb3_metashape.experiments.cli.main`) and exit with its status."""
    try:
        from sb3_metashape.experiments.cli import main as cli_main
    except ImportError as exc:  # an extra is not installed (MissingExtraError): say which, without a traceback
        if getattr(exc, "extra", None) is None:
            raise
        sys.exit(f"sb3-metashape: error: {exc}")
    sys.exit(cli_main())


if __name__ == "__main__":
    main()
