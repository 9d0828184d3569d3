"""`python -m agents …` and the `agents` command (how the supervisor starts its children too).

The CLI is imported only when it runs: a sweep's worker processes, started by spawning this
interpreter again, then do not load typer and rich.
"""


def main() -> None:
    from agents.apps.cli import main as cli_main

    cli_main()


if __name__ == "__main__":
    main()
