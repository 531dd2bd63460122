import pytest

from conftest import ROOT


def test_quick_start_is_two_commands_and_ci_runs_the_second():
    text = (ROOT / "README.md").read_text()
    block = text.split("## Quick start", 1)[1].split("```sh\n", 1)[1].split("```", 1)[0]
    commands = [line for line in block.splitlines() if line.strip()]
    assert len(commands) == 2 and "fieldloc demo" in commands[0] and "pytest" in commands[1]
    assert commands[1] in (ROOT / ".ci" / "run").read_text().splitlines()


def _resolve(argv: list[str]):
    """(the click command that `fieldloc argv...` names, the arguments left for it); AssertionError if none."""
    import typer

    from fieldloc.service.cli import app

    cmd, path = typer.main.get_command(app), ["fieldloc"]
    while hasattr(cmd, "commands") and argv and not argv[0].startswith("-"):
        sub = cmd.commands.get(argv[0])
        assert sub is not None, f"{' '.join(path)} has no command {argv[0]!r}"
        cmd, argv, path = sub, argv[1:], path + [argv[0]]
    return cmd, argv, " ".join(path)


def _check_parses(line: str) -> str:
    import shlex

    from typer.exceptions import TyperException

    argv = shlex.split(line)
    argv = argv[argv.index("fieldloc") + 1:] if "fieldloc" in argv else argv[1:]
    cmd, rest, path = _resolve(argv)
    if rest and not hasattr(cmd, "commands"):  # a bare mention names a command; an example must parse
        try:
            cmd.make_context(path, list(rest))
        except TyperException as e:
            raise AssertionError(f"{line!r}: {e.format_message()}") from None
    return path


def _commands(text: str) -> list[str]:
    """Every `fieldloc ...` in inline code or at the start of a code block's line (split at &&, | and a
    background &)."""
    import re

    found = re.findall(r"`((?:\.venv/bin/)?fieldloc(?: [^`]*)?)`", text)
    for block in re.findall(r"```(?:sh)?\n(.*?)```", text, flags=re.S):
        found += [line for line in block.splitlines() if "fieldloc " in line]
    return [part.strip() for line in found for part in re.split(r"&&|\s\|\s|\s&(?:\s|$)", line)
            if re.match(r"\s*(\.venv/bin/)?fieldloc\b", part.strip())]


def test_every_command_in_the_readme_exists_and_every_example_parses():
    import typer

    from fieldloc.service.cli import app

    text = (ROOT / "README.md").read_text()
    named = {_check_parses(line) for line in _commands(text)}
    leaves, stack = set(), [("fieldloc", typer.main.get_command(app))]
    while stack:
        path, cmd = stack.pop()
        if hasattr(cmd, "commands"):
            stack += [(f"{path} {name}", sub) for name, sub in cmd.commands.items()]
        else:
            leaves.add(path)
    assert leaves <= named, f"commands the README does not show: {sorted(leaves - named)}"


def test_every_command_help_has_an_example_that_parses():
    import typer

    from fieldloc.service.cli import app

    stack = [typer.main.get_command(app)]
    while stack:
        cmd = stack.pop()
        if hasattr(cmd, "commands"):
            stack += list(cmd.commands.values())
            continue
        examples = [line.split("Example:", 1)[1] for line in (cmd.help or "").splitlines() if "Example:" in line]
        assert examples, f"{cmd.name}: no example in its help"
        for example in examples:
            for line in _commands(f"`{example.strip()}`") or [example]:
                _check_parses(line)


@pytest.mark.slow
def test_fieldloc_without_arguments_says_what_to_do_first_and_version_is_quiet():
    from conftest import fieldloc

    r = fieldloc()
    assert "First: fieldloc demo" in r.stdout and "Commands" in r.stdout
    r = fieldloc("--version")
    assert r.returncode == 0 and r.stdout.startswith("fieldloc ") and r.stderr == ""
