"""`python -m sg2loc.cli`: the same entry point as the `sg2loc` console script."""
from . import main

raise SystemExit(main())
