"""CLI subcommands: argument parsing only; each calls one library function."""
