"""The repository stands on its own: nothing outside tests/ points outside it or cites an issue number.

Scenario: every file git tracks outside tests/ is read as text (binary files are skipped). A reader of
the code and docs must find every fact and reason in the repository itself, so no file may

  * cite an issue or pull request by number ("issue #7", "issue 15"): the reason belongs in the text,
    and git keeps the history;
  * point at a path outside the checkout: a `shared/` folder beside it, a `../` that climbs out of the
    repository, or an absolute path, except the few system paths that are part of the product
    (ALLOWED_ABSOLUTE: where it installs, what it reads from the kernel, the console's URL routes) and
    the wire's keys written as topics ("/robot/state", wire_topics);
  * hold a Markdown link that does not resolve to a tracked file (or folder) of the repository, or to a
    heading of the Markdown file it names;
  * name a Markdown document (`food_dataset.md`, `docs/x.md`) that is not one of the repository's.

The checkers are plain functions of (path, text), so the last tests plant offenders in synthetic files
and prove each one is caught.
"""

from __future__ import annotations

import posixpath
import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Absolute paths that are part of the product, by prefix (a whole path component), with why.
ALLOWED_ABSOLUTE = {
    "/etc/curvvae": "the installed settings, credentials and router config",
    "/etc/systemd/system": "where an administrator overrides units",
    "/etc/sysusers.d": "the curvvae user's declaration",
    "/etc/prometheus": "the site's Prometheus, which the guide extends",
    "/etc/grafana": "the site's Grafana provisioning",
    "/etc/hosts": "name resolution, which the guide has you edit for two hosts",
    "/var/lib/curvvae": "the services' state: models, recordings",
    "/var/lib/grafana": "where the dashboard is provisioned",
    "/opt/curvvae": "the install prefix",
    "/opt/wheels": "the guide's example of an offline wheel folder",
    "/usr/local/lib/systemd": "where the units are installed",
    "/usr/lib/systemd": "systemd's own unit folder",
    "/run/systemd": "systemd's runtime folder (is systemd running?)",
    "/usr/bin": "interpreters and tools (env, chromium, chromedriver)",
    "/usr/sbin/nologin": "the service user's shell",
    "/bin/sh": "the shell of generated wrappers",
    "/proc": "the kernel's process and socket tables",
    "/dev": "devices: null, urandom, cpu_dma_latency, shm",
    "/tmp": "scratch space in examples",
    "/api": "the console's HTTP routes",
    "/static": "the console's HTTP routes",
    "/vendor": "the console's HTTP routes",
}

ISSUE_RE = re.compile(r"\b(?:issues?|pull\s+requests?)\s*#?\s*\d+|\bPR\s*#\s*\d+", re.IGNORECASE)
SHARED_RE = re.compile(r"(?<![\w./-])(?:\.\./)*shared/")
PARENT_RE = re.compile(r"(?<![\w.-])((?:\.\./)+[\w.@+*-]*(?:/[\w.@+*-]+)*)")
# An absolute path of at least two components, not part of a URL, a relative path or a variable's value.
ABS_RE = re.compile(r"(?<![\w.~\\$%{}<>*+\-/)\]])(/[A-Za-z_][\w.@+-]*(?:/[\w.@+*-]+)+)")
SHELL_VAR_RE = re.compile(r"\"\$\{?\w+\}?\"")  # "$REPO"/deploy/x: a path under a variable, not absolute

MD_NAME_RE = re.compile(r"(?<![\w./-])((?:\.{1,2}/)?\w[\w./-]*\.md)\b")
VAR_PATH_RE = re.compile(r"\"?\$\{?\w+\}?\"?/[\w./*-]*")  # "$REPO"/docs/x.md: computed, not cited
GENERATED_MD = {"report.md": "written by `curvvae trials report` into a run's folder"}
MD_LINK_RE = re.compile(r"!?\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HTML_LINK_RE = re.compile(r"<(?:img|a)\b[^>]*?\b(?:src|href)=\"([^\"]+)\"", re.IGNORECASE)
FENCE_RE = re.compile(r"^(```|~~~).*?^\1", re.MULTILINE | re.DOTALL)
CODE_SPAN_RE = re.compile(r"`[^`\n]*`")
HEADING_RE = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$", re.MULTILINE)
SCHEME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


def tracked_files() -> list[str]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        pytest.skip(f"not a git checkout ({e}): these checks read `git ls-files`")
    return [p for p in out.decode().split("\0") if p]


def read_text(path: Path) -> str | None:
    """The file as text, or None for a binary file (a NUL byte, or not UTF-8)."""
    try:
        blob = path.read_bytes()
    except (FileNotFoundError, IsADirectoryError):  # deleted in the work tree, or a submodule
        return None
    if b"\0" in blob[:8192]:
        return None
    try:
        return blob.decode("utf-8")
    except UnicodeDecodeError:
        return None


def line_of(text: str, pos: int) -> int:
    return text.count("\n", 0, pos) + 1


def issue_references(rel: str, text: str) -> list[str]:
    return [f"{rel}:{line_of(text, m.start())}: {m.group(0)!r}" for m in ISSUE_RE.finditer(text)]


def wire_topics() -> set[str]:
    """The first chunks of the wire's keys below the prefix ("/robot/state" is a recorded topic, not a file)."""
    from curvvae_proto.keys import KEYS, Keys

    keys = [getattr(KEYS, name) for name, v in vars(Keys).items() if isinstance(v, property)]
    return {"/" + k.removeprefix(KEYS.prefix + "/").split("/")[0] for k in keys}


_TOPICS = wire_topics()


def allowed_absolute(path: str) -> bool:
    return any(path == p or path.startswith(p + "/") for p in (*ALLOWED_ABSOLUTE, *_TOPICS))


def outside_pointers(rel: str, text: str) -> list[str]:
    """`shared/` folders, `../` that leave the repository, absolute paths not in ALLOWED_ABSOLUTE."""
    found = []
    for m in SHARED_RE.finditer(text):
        found.append(f"{rel}:{line_of(text, m.start())}: {text[m.start():m.start() + 60].split()[0]!r} "
                     "(a shared/ folder outside the repository)")
    here = posixpath.dirname(rel)
    for m in PARENT_RE.finditer(text):
        target = posixpath.normpath(posixpath.join(here, m.group(1)))
        if target == ".." or target.startswith("../"):
            found.append(f"{rel}:{line_of(text, m.start())}: {m.group(1)!r} (climbs out of the repository)")
    scanned = SHELL_VAR_RE.sub("VAR", text)
    for m in ABS_RE.finditer(scanned):
        if not allowed_absolute(m.group(1)):
            found.append(f"{rel}:{line_of(scanned, m.start())}: {m.group(1)!r} (an absolute path outside the "
                         "repository; product paths go in ALLOWED_ABSOLUTE)")
    return found


def missing_documents(rel: str, text: str, files: set[str]) -> list[str]:
    """Markdown files named in `rel` that are not tracked: relative to the root, to `rel`'s folder, or as the
    tail of a tracked path (`planner/README.md`)."""
    found = []
    scanned = VAR_PATH_RE.sub("", text)
    for m in MD_NAME_RE.finditer(scanned):
        name = m.group(1)
        here = posixpath.normpath(posixpath.join(posixpath.dirname(rel), name))
        if (name in GENERATED_MD or posixpath.normpath(name) in files or here in files
                or any(f.endswith("/" + name) for f in files)):
            continue
        found.append(f"{rel}:{line_of(scanned, m.start())}: {name} is not a document of the repository")
    return found


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]|<[^>]+>", "", heading)
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
    return re.sub(r"[^\w\- ]", "", text.strip().lower()).replace(" ", "-")


def anchors(text: str) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for m in HEADING_RE.finditer(FENCE_RE.sub("", text)):
        s = slug(m.group(1))
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(s if n == 0 else f"{s}-{n}")
    return out


def broken_links(rel: str, text: str, files: set[str], read=lambda rel: read_text(REPO / rel)) -> list[str]:
    """Markdown (and HTML img/a) links of `rel` that do not resolve to a tracked file, folder or heading."""
    dirs = {posixpath.dirname(f) for f in files}
    dirs |= {d for f in dirs for d in _parents(f)}
    prose = CODE_SPAN_RE.sub("", FENCE_RE.sub("", text))
    found = []
    for m in [*MD_LINK_RE.finditer(prose), *HTML_LINK_RE.finditer(prose)]:
        link = m.group(1)
        if SCHEME_RE.match(link) or link.startswith("//"):
            continue  # a web address
        where = f"{rel}:{line_of(prose, m.start())}: ({link})"
        target, _, anchor = link.partition("#")
        if target.startswith("/"):
            found.append(f"{where} is an absolute path; links are relative to the file")
            continue
        path = posixpath.normpath(posixpath.join(posixpath.dirname(rel), target)) if target else rel
        if path == ".." or path.startswith("../"):
            found.append(f"{where} leaves the repository")
        elif path not in files and path.rstrip("/") not in dirs:
            found.append(f"{where}: {path} is not a file of the repository")
        elif anchor and path.endswith(".md") and path in files:
            body = text if path == rel else (read(path) or "")
            if anchor not in anchors(body):
                found.append(f"{where}: {path} has no heading #{anchor}")
    return found


def _parents(path: str):
    while path:
        path = posixpath.dirname(path)
        yield path


@pytest.fixture(scope="module")
def repo_texts() -> dict[str, str]:
    texts = {}
    for rel in tracked_files():
        if rel.startswith("tests/"):
            continue
        text = read_text(REPO / rel)
        if text is not None:
            texts[rel] = text
    return texts


def test_no_file_outside_tests_cites_an_issue_number(repo_texts):
    found = [hit for rel, text in repo_texts.items() for hit in issue_references(rel, text)]
    assert not found, "issue numbers (say the reason instead):\n" + "\n".join(found)


def test_no_file_outside_tests_points_outside_the_repository(repo_texts):
    found = [hit for rel, text in repo_texts.items() for hit in outside_pointers(rel, text)]
    assert not found, "pointers outside the repository:\n" + "\n".join(found)


def test_markdown_links_resolve_inside_the_repository(repo_texts):
    files = set(tracked_files())
    found = [hit for rel, text in repo_texts.items() if rel.endswith(".md")
             for hit in broken_links(rel, text, files)]
    assert not found, "broken links:\n" + "\n".join(found)


def test_every_markdown_document_named_is_in_the_repository(repo_texts):
    files = set(tracked_files())
    found = [hit for rel, text in repo_texts.items() for hit in missing_documents(rel, text, files)]
    assert not found, "documents that are not in the repository:\n" + "\n".join(found)


# --- the checkers catch what they are for ---------------------------------------------------------------


def test_issue_checker_catches_planted_references():
    text = "fine line\n# see issue #7\nas asked in Issue 15, and PR #3\nissues #2\n"
    hits = issue_references("pkg/mod.py", text)
    assert [h.split(":")[1] for h in hits] == ["2", "3", "3", "4"], hits
    assert issue_references("pkg/mod.py", "an issue with the plan; issue a command; #7 tines; tissue 3") == []


def test_outside_checker_catches_planted_pointers():
    planted = {
        "see shared/reference/gen3_7dof.md": "shared/",
        "see ../shared/design/ARCHITECTURE.md": "shared/",
        "docs/x.md: [a](../../outside.md)": "climbs out",
        "open('/work/shared/data/model.pt')": "'/work/shared/data/model.pt'",
        "copy from /home/someone/notes.md": "'/home/someone/notes.md'",
        "(/tmpx/notes/common.md)": "'/tmpx/notes/common.md'",
    }
    for text, expected in planted.items():
        hits = outside_pointers("docs/x.md", text)
        assert any(expected in h for h in hits), (text, hits)
    assert len(outside_pointers("docs/x.md", "../../a and ../../b")) == 2


def test_outside_checker_passes_product_paths_and_repository_paths():
    clean = [
        "settings in /etc/curvvae/planner.toml and /var/lib/curvvae/models",
        "ExecStart=/opt/curvvae/bin/curvvae-planner",
        "Documentation=file:/opt/curvvae/share/doc/curvvae/deployment.md",
        "#!/usr/bin/env bash",
        "> /dev/null; /proc/net/tcp",
        "https://github.com/travers-rhodes/IROS2022CurvVAE/tree/banana_demo",
        "curvvae/robot/state and tcp/127.0.0.1:7447 and m/s and rad/s²",
        'install "$REPO"/deploy/zenoh/*.json5 "$D_PREFIX/share"',
        "docs/x.md links ../README.md",  # from docs/ one level up is the repository root
        "env PATH=/tmp/nocc",
        "fetch('/api/preview')",
        ".venv/bin/python and services/shared_state.py",
        'Channel("/robot/state", ...) and "/fork/latent"',
    ]
    for text in clean:
        assert outside_pointers("docs/x.md", text) == [], text


def test_link_checker_catches_planted_links():
    files = {"README.md", "docs/a.md", "docs/b.md", "docs/img.png", "services/planner/README.md"}
    bodies = {"docs/b.md": "# Title\n\n## 5. The (simulated) robot\n\n## Twice\n\n## Twice\n"}
    good = ("[b](b.md) [b](b.md#5-the-simulated-robot) [t](b.md#twice-1) ![i](img.png) [up](../README.md) "
            "[dir](../services/planner/) [self](#local) <img src=\"img.png\"> [web](https://example.org/x) "
            "`[not](a/link)`\n\n## Local\n")
    assert broken_links("docs/a.md", good, files, read=bodies.get) == []
    bad = {
        "[x](missing.md)": "not a file",
        "[x](../../outside.md)": "leaves the repository",
        "[x](/work/shared/design/ARCHITECTURE.md)": "absolute path",
        "[x](b.md#no-such-heading)": "no heading",
        "[x](#nowhere)": "no heading",
        '<img src="gone.png">': "not a file",
    }
    for text, expected in bad.items():
        hits = broken_links("docs/a.md", text, files, read=bodies.get)
        assert len(hits) == 1 and expected in hits[0], (text, hits)


def test_document_checker_catches_planted_names():
    files = {"README.md", "docs/gen3.md", "services/planner/README.md"}
    clean = ("docs/gen3.md, gen3.md (from docs/), planner/README.md, ../README.md, README.md, "
             'install "$REPO"/docs/x.md "$D_PREFIX/share/doc/x.md", writes report.md')
    assert missing_documents("docs/a.md", clean, files) == []
    for text in ("every number comes from food_dataset.md", "see shared/reference/gen3_7dof.md",
                 "docs/architecture.md", "(paper_results.md)"):
        hits = missing_documents("curvvae/x.py", text, files)
        assert len(hits) == 1 and "not a document of the repository" in hits[0], (text, hits)
