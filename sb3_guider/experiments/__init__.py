"""
Experiments: typed Python functions for the pipelines the ``guider`` sub-commands run.

The layer above :mod:`sb3_guider.evaluation` and below :mod:`sb3_guider.commands`: everything a Python user calls to
reproduce, tune or archive a run, without argparse. The commands only parse arguments and print.
"""
