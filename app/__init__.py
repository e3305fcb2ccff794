"""sg2loc web explorer (viser viewer + FastAPI). Filled by the explorer issue."""
