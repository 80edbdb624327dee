"""Recipes as files: ``main.py --config FILE`` reads a TOML file of option defaults.

A recipe is a flat TOML table whose keys are main.py's long option names (``train-mode = "sparse+photo"``;
``train_mode`` works too) and whose values are what the command line would take: a string or number for an
option with a value, a list for one with several (``crop = [256, 1216]``), ``true`` for a switch (``false``
leaves it off). The file becomes command-line tokens placed *before* the real command line, so that argparse
checks and converts them exactly as it does typed options and an option typed on the command line wins
(argparse keeps the last value). TOML because Python 3.11 reads it with the standard library (``tomllib``:
no new dependency) and, unlike JSON, it has comments, where each recipe says what it reproduces.

Relative paths in a recipe are relative to the working directory, as on the command line.
"""
from __future__ import annotations

import argparse
import hashlib
import tomllib
from pathlib import Path

CONFIG_FLAG = "--config"


class ConfigError(ValueError):
    """A recipe file that cannot be used: the message names the file (and the key)."""


def config_path(argv: list[str], flags: tuple[str, ...] = (CONFIG_FLAG,)) -> Path | None:
    """The ``--config FILE`` (or ``--config=FILE``) of ``argv``, or None; ConfigError when given twice.
    ``flags``: the spellings argparse reads as --config (``config_flags``: its unambiguous prefixes too)."""
    found = []
    for i, arg in enumerate(argv):
        if arg in flags:
            if i + 1 >= len(argv):
                raise ConfigError("--config: expected one argument (a .toml file)")
            found.append(argv[i + 1])
        elif arg.startswith("--") and "=" in arg and arg.split("=", 1)[0] in flags:
            found.append(arg.split("=", 1)[1])
    if len(found) > 1:
        raise ConfigError(f"--config given {len(found)} times ({', '.join(found)}): give one recipe file")
    return Path(found[0]) if found else None


def config_flags(parser: argparse.ArgumentParser) -> tuple[str, ...]:
    """``--config`` and the prefixes of it that argparse (``allow_abbrev``) reads as --config: ``--conf FILE``
    must load the recipe too, not only be recorded in args.json as if it had."""
    others = [flag for action in parser._actions for flag in action.option_strings
              if flag.startswith("--") and flag != CONFIG_FLAG]
    if not parser.allow_abbrev:
        return (CONFIG_FLAG,)
    return tuple(CONFIG_FLAG[:n] for n in range(3, len(CONFIG_FLAG) + 1)
                 if not any(other.startswith(CONFIG_FLAG[:n]) for other in others))


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes (read in 1 MiB blocks: checkpoints are megabytes)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_config(path: Path) -> dict:
    """The table of recipe ``path``; ConfigError (naming the file) when it is missing or not valid TOML."""
    try:
        with open(path, "rb") as handle:
            table = tomllib.load(handle)
    except FileNotFoundError:
        raise ConfigError(f"--config {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"--config {path}: cannot read it ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config {path}: not valid TOML ({exc})") from None
    return table


def config_tokens(table: dict, parser: argparse.ArgumentParser, path: Path) -> list[str]:
    """The command-line tokens that set ``table``'s options of ``parser``; ConfigError names the key that
    is not an option of main.py or whose value is of the wrong kind."""
    by_name = {}
    for action in parser._actions:  # argparse has no public API for "the action of this flag"
        for flag in action.option_strings:
            if flag.startswith("--"):
                by_name[flag[2:]] = (flag, action)
    tokens = []
    for key, value in table.items():
        name = key.replace("_", "-")
        if name not in by_name or name == CONFIG_FLAG[2:] or name == "help":
            where = "a TOML table: write the options as top-level keys" if isinstance(value, dict) else \
                "not an option of main.py (main.py --help lists them)"
            raise ConfigError(f"--config {path}: key {key!r}: {where}")
        flag, action = by_name[name]
        takes_value = action.nargs != 0
        if isinstance(value, bool):
            if value and action.nargs not in (0, "?"):
                raise ConfigError(f"--config {path}: key {key!r}: {flag} takes a value, not true")
            tokens += [flag] if value else []
        elif not takes_value:
            raise ConfigError(f"--config {path}: key {key!r}: {flag} is a switch: write true or false")
        elif isinstance(value, list):
            if action.nargs in (None, "?") or not value:
                raise ConfigError(f"--config {path}: key {key!r}: {flag} takes one value, not a list")
            tokens += [flag, *map(_token, value)]
        elif isinstance(value, (str, int, float)):
            tokens += [flag, _token(value)]
        else:
            raise ConfigError(f"--config {path}: key {key!r}: a {type(value).__name__} is not an option value")
    _check_tokens(tokens, parser, path)
    return tokens


def _token(value) -> str:
    return repr(value) if isinstance(value, float) else str(value)


def _check_tokens(tokens: list[str], parser: argparse.ArgumentParser, path: Path) -> None:
    """Parse the recipe's tokens alone, so that a bad value is reported with the file's name."""
    def fail(message: str):
        raise ConfigError(f"--config {path}: {message}")

    parser.error = fail  # the caller's throwaway parser: an instance attribute, not argparse's method
    parser.parse_known_args(tokens)


def expand_config(argv: list[str], parser: argparse.ArgumentParser) -> list[str]:
    """``argv`` with its recipe's tokens in front (the ``--config FILE`` itself stays, so that the run records
    it); ``argv`` unchanged without ``--config``. ``parser``: a throwaway main.py parser (its error method is
    replaced)."""
    path = config_path(argv, config_flags(parser))
    if path is None:
        return list(argv)
    return config_tokens(read_config(path), parser, path) + list(argv)
