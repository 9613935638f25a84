"""``python -m uwb_ibe`` is the ``uwb-ibe`` command."""
from uwb_ibe.cli import main

main()
