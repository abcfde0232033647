"""The qspm command line."""
