"""Verify a dataset folder: manifest, schema and generator version, file sizes and every file's sha256.

    python -m data_tools.verify DIR [--allow-version-mismatch]

``--allow-version-mismatch`` accepts data of another ``generator_version`` than this code's (warns).
"""

from fgcltp_jax.data.store import main

if __name__ == "__main__":
    raise SystemExit(main(["verify", *__import__("sys").argv[1:]]))
