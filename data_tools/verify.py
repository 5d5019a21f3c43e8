"""Verify a dataset folder: manifest, schema version, file sizes and every file's sha256.

    python -m data_tools.verify DIR
"""

from fgcltp_jax.data.store import main

if __name__ == "__main__":
    raise SystemExit(main(["verify", *__import__("sys").argv[1:]]))
