"""A small Dockerfile and .dockerignore reader for the deployment tests (no Docker engine here).

Enough of the Dockerfile grammar for this repository's file: parser directives, comments,
line continuations, instruction flags (``--mount=...``, ``--from=...``), JSON (exec) and
shell forms, ``ARG``/``ENV`` with ``${VAR}`` / ``${VAR:-default}`` substitution, stages and
the stage each ``FROM`` builds on. The .dockerignore matcher follows Docker's rules: paths
relative to the context root, ``*`` and ``?`` within one path element, ``**`` across
elements, ``!`` re-includes, the last matching line wins, and a pattern that matches a
directory excludes everything under it.
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

__all__ = ["Instruction", "Stage", "Dockerfile", "DockerIgnore", "substitute", "copy_context"]


@dataclass
class Instruction:
    cmd: str  # upper case: FROM, RUN, COPY, ...
    raw: str  # arguments after the keyword, continuations joined, flags included
    line: int  # 1-based line of the keyword
    flags: dict[str, str] = field(default_factory=dict)
    rest: str = ""  # arguments without the leading --flags

    def exec_form(self) -> list[str] | None:
        """The JSON array of an exec-form RUN/CMD/ENTRYPOINT/HEALTHCHECK CMD, else None."""
        text = self.rest
        if self.cmd == "HEALTHCHECK":
            m = re.match(r"CMD\s+(.*)$", text, re.S)
            if not m:
                return None
            text = m.group(1)
        text = text.strip()
        if text.startswith("["):
            try:
                value = json.loads(text)
            except json.JSONDecodeError:
                return None
            if isinstance(value, list) and all(isinstance(v, str) for v in value):
                return value
        return None

    def command_words(self) -> list[str]:
        """The command as words: the exec-form array, or a shell split of the shell form."""
        form = self.exec_form()
        if form is not None:
            return form
        text = self.rest
        if self.cmd == "HEALTHCHECK":
            text = re.sub(r"^CMD\s+", "", text)
        return ["sh", "-c", text]


@dataclass
class Stage:
    index: int
    base: str  # the FROM image or stage reference, unsubstituted
    name: str | None
    instructions: list[Instruction]

    def all(self, cmd: str) -> list[Instruction]:
        return [i for i in self.instructions if i.cmd == cmd]


_FLAG = re.compile(r"^--([a-z-]+)(?:=(\S*))?\s*")


def _split_flags(text: str) -> tuple[dict[str, str], str]:
    flags: dict[str, str] = {}
    text = text.lstrip()
    while True:
        m = _FLAG.match(text)
        if not m:
            return flags, text
        flags[m.group(1)] = m.group(2) or ""
        text = text[m.end() :]


def substitute(text: str, env: dict[str, str]) -> str:
    """Docker's ``$VAR``, ``${VAR}``, ``${VAR:-default}`` and ``${VAR:+alt}`` substitution."""

    def repl(m: re.Match) -> str:
        name = m.group(1) or m.group(2)
        op, word = m.group(3), m.group(4)
        value = env.get(name)
        if op == ":-":
            return value if value else substitute(word, env)
        if op == ":+":
            return substitute(word, env) if value else ""
        return value or ""

    return re.sub(
        r"\$(?:([A-Za-z_][A-Za-z0-9_]*)|\{([A-Za-z_][A-Za-z0-9_]*)(?:(:[-+])((?:[^{}]|\{[^{}]*\})*))?\})", repl, text
    )


def parse_env(rest: str) -> dict[str, str]:
    """``ENV a=1 b="two words"`` (or the legacy ``ENV a value``) as a dict, unsubstituted."""
    words = shlex.split(rest, posix=True)
    if words and "=" not in words[0]:
        return {words[0]: " ".join(words[1:])}
    out = {}
    for w in words:
        k, _, v = w.partition("=")
        out[k] = v
    return out


class Dockerfile:
    def __init__(self, path: Path):
        self.path = Path(path)
        self.text = self.path.read_text()
        self.directives: dict[str, str] = {}
        self.instructions = self._parse(self.text)
        self.global_args: dict[str, str] = {}
        self.stages: list[Stage] = []
        for ins in self.instructions:
            if ins.cmd == "FROM":
                m = re.match(r"(\S+)(?:\s+AS\s+(\S+))?\s*$", ins.rest, re.I)
                assert m, f"line {ins.line}: cannot read FROM {ins.rest!r}"
                self.stages.append(Stage(len(self.stages), m.group(1), m.group(2), []))
            elif not self.stages:
                assert ins.cmd == "ARG", f"line {ins.line}: only ARG may precede the first FROM"
                name, _, default = ins.rest.strip().partition("=")
                self.global_args[name] = default.strip().strip('"')
            else:
                self.stages[-1].instructions.append(ins)

    def _parse(self, text: str) -> list[Instruction]:
        lines = text.splitlines()
        out: list[Instruction] = []
        i, in_header = 0, True
        while i < len(lines):
            line = lines[i]
            stripped = line.strip()
            if in_header:
                m = re.match(r"#\s*([a-z]+)\s*=\s*(\S+)\s*$", stripped)
                if m:
                    self.directives[m.group(1)] = m.group(2)
                    i += 1
                    continue
                in_header = False
            if not stripped or stripped.startswith("#"):
                i += 1
                continue
            start = i
            parts = [line]
            while parts[-1].rstrip().endswith("\\") and i + 1 < len(lines):
                parts[-1] = parts[-1].rstrip()[:-1]
                i += 1
                nxt = lines[i]
                if nxt.strip().startswith("#"):  # comment lines inside a continuation are dropped
                    parts.append("\\")
                    continue
                parts.append(nxt)
            i += 1
            joined = " ".join(p.strip() for p in parts if p.strip() != "\\")
            keyword, _, raw = joined.partition(" ")
            flags, rest = _split_flags(raw)
            out.append(Instruction(keyword.upper(), raw.strip(), start + 1, flags, rest.strip()))
        return out

    # -- stages ------------------------------------------------------------------------
    def stage(self, name: str) -> Stage:
        for s in self.stages:
            if s.name == name:
                return s
        raise KeyError(name)

    @property
    def final(self) -> Stage:
        return self.stages[-1]

    def build_args(self, **overrides: str) -> dict[str, str]:
        args = dict(self.global_args)
        args.update(overrides)
        return args

    def chain(self, stage: Stage, **build_args: str) -> list[Stage]:
        """``stage`` and the stages it builds on, the root first."""
        args = self.build_args(**build_args)
        out = [stage]
        while True:
            base = substitute(out[0].base, args)
            prior = [s for s in self.stages[: out[0].index] if s.name == base]
            if not prior:
                return out
            out.insert(0, prior[-1])

    def image_of(self, stage: Stage, **build_args: str) -> str:
        """The external image a stage ultimately builds on."""
        return substitute(self.chain(stage, **build_args)[0].base, self.build_args(**build_args))

    def env_of(self, stage: Stage, **build_args: str) -> dict[str, str]:
        """The ENV a container of ``stage`` starts with (the Dockerfile's share of it)."""
        env: dict[str, str] = {}
        for s in self.chain(stage, **build_args):
            for ins in s.all("ENV"):
                for k, v in parse_env(ins.rest).items():
                    env[k] = substitute(v, {**env, "PATH": env.get("PATH", "")}) if "$" in v else v
        return env

    def user_of(self, stage: Stage, **build_args: str) -> str | None:
        user = None
        for s in self.chain(stage, **build_args):
            for ins in s.all("USER"):
                user = ins.rest.strip()
        return user


class DockerIgnore:
    def __init__(self, path: Path):
        self.rules: list[tuple[bool, re.Pattern]] = []
        for line in Path(path).read_text().splitlines():
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            negate = line.startswith("!")
            pattern = line[1:].strip() if negate else line
            pattern = str(PurePosixPath("/" + pattern))[1:] or "."  # filepath.Clean, no leading /
            self.rules.append((negate, re.compile(self._regex(pattern))))

    @staticmethod
    def _regex(pattern: str) -> str:
        out, i = "^", 0
        while i < len(pattern):
            c = pattern[i]
            if pattern.startswith("**/", i):
                out += "(?:.*/)?"
                i += 3
                continue
            if pattern.startswith("**", i):
                out += ".*"
                i += 2
                continue
            if c == "*":
                out += "[^/]*"
            elif c == "?":
                out += "[^/]"
            elif c == "[":
                j = pattern.index("]", i)
                out += "[" + pattern[i + 1 : j].replace("!", "^", 1) + "]"
                i = j
            else:
                out += re.escape(c)
            i += 1
        return out + "$"

    def excluded(self, path: str) -> bool:
        """Whether ``path`` (relative to the context root, / separators) stays out of the context."""
        parts = PurePosixPath(path).parts
        prefixes = ["/".join(parts[: n + 1]) for n in range(len(parts))]
        result = False
        for negate, rx in self.rules:
            if any(rx.match(p) for p in prefixes):
                result = not negate
        return result


def copy_context(dockerfile: Dockerfile, stage: Stage, context: Path, dest_root: Path, ignore: DockerIgnore) -> None:
    """Do the stage's plain ``COPY`` lines (no ``--from``) into ``dest_root`` standing for its
    WORKDIR, leaving out what the .dockerignore keeps out of the build context."""
    for ins in stage.all("COPY"):
        if "from" in ins.flags:
            continue
        words = ins.exec_form() or shlex.split(ins.rest)
        *sources, dest = words
        assert not PurePosixPath(dest).is_absolute(), f"line {ins.line}: COPY to an absolute path"
        to_dir = dest.endswith("/") or dest in (".", "./") or len(sources) > 1
        target = dest_root / dest
        for src in sources:
            src_path = context / src
            assert src_path.exists(), f"line {ins.line}: COPY source {src} not in the context"
            if src_path.is_dir():
                for f in sorted(src_path.rglob("*")):
                    rel = f.relative_to(context).as_posix()
                    if f.is_file() and not ignore.excluded(rel):
                        out = target / f.relative_to(src_path)
                        out.parent.mkdir(parents=True, exist_ok=True)
                        shutil.copy2(f, out)
            else:
                if ignore.excluded(src_path.relative_to(context).as_posix()):
                    continue
                out = target / src_path.name if to_dir else target
                out.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src_path, out)
