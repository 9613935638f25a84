"""``python -m uwb_ibe.cli`` is the ``uwb-ibe`` command, as ``python -m uwb_ibe`` is."""
from uwb_ibe.cli import main

main()
