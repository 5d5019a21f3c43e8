"""Dataset generation and inspection commands: ``python -m data_tools.<name>``."""
