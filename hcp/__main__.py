"""``python -m hcp``: the command line (see :mod:`hcp.cli`)."""

if __name__ == "__main__":
    from hcp.cli import main

    raise SystemExit(main())
