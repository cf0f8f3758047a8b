"""Experiments of the paper's section 5: domains, the methods registry, the runner, statistics and figures.

Nothing in the library imports this package. It needs the ``experiments`` extra
(``pip install 'sb3-metashape[experiments]'``); importing it without raises :class:`MissingExtraError`, which names
the missing packages.
"""

from importlib.util import find_spec

__all__ = ["MissingExtraError", "REQUIRED_PACKAGES"]

#: the modules of the ``experiments`` extra, with the name pip installs each by
REQUIRED_PACKAGES = {"yaml": "pyyaml", "scipy": "scipy", "matplotlib": "matplotlib",
                     "rliable": "rliable"}


class MissingExtraError(ImportError):
    """Packages of an extra of sb3-metashape are not installed.

    :param extra: the extra that installs them (also the attribute ``extra``)
    :param packages: their names on PyPI
    """

    def __init__(self, extra: str, packages: list[str]) -> None:
        super().__init__(f"the {extra} need {', '.join(packages)}, which {'is' if len(packages) == 1 else 'are'} "
                         f"not installed: pip install 'sb3-metashape[{extra}]'")
        self.extra = extra
        self.packages = packages


def _check_requirements() -> None:
    missing = [package for module, package in REQUIRED_PACKAGES.items() if find_spec(module) is None]
    if missing:
        raise MissingExtraError("experiments", missing)


_check_requirements()
