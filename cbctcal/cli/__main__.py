"""``python -m cbctcal.cli``: the ``cbctcal`` command line."""

from . import main

main(prog_name="cbctcal")
