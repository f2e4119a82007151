"""``python -m evovla_sb3.cli``: the ``evovla`` command line."""

from evovla_sb3.cli import main

main()
