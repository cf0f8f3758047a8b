"""Experiments of the paper's section 5: domains, the methods registry, the runner, statistics and figures.

Nothing in the library imports this package.
"""
