"""Message schemas of every qspm Zenoh key (see messages.py and README.md)."""
