"""mkdocs hooks of the documentation site (`mkdocs.yml`): the pages are written to read
on GitHub too, so their links are relative to where each file lives in the repository
(`docs/design.md`, `../benchmarks/RESULTS.md`). The site is built from `docs/` and also
shows the README (as its home page) and every file outside `docs/` that a page links to
(the results write-ups, their figures and tables, LICENSE), each at its repository path.

- `on_files` adds those files: the README as `index.md`, then, following links from
  page to page, every linked repository file outside `docs/`.
- `on_page_markdown` rewrites each relative link from its repository path to the page's
  place in the site. A link to a file that does not exist is left as written, so
  `mkdocs build --strict` fails on it.
"""

from __future__ import annotations

import posixpath
import re
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parent.parent
LINK = re.compile(r"(\]\()([^)\s]+)(\))")
HOME = "README.md"
SEEDS = ("benchmarks/RESULTS.md", "benchmarks/README.md")

# {site path (src_uri): repository path}, of every file of the site.
_repo_of: dict[str, str] = {}


def _site_of(repo_path: str) -> str:
    if repo_path == HOME:
        return "index.md"
    if repo_path.startswith("docs/"):
        return repo_path.removeprefix("docs/")
    return repo_path


def _resolve(repo_path: str, target: str) -> str | None:
    """The repository file that the link `target` (its anchor dropped) in the file
    `repo_path` points to (a folder's README.md for a folder), or None: an external link,
    or one to nothing (left as written, for the strict build to report)."""
    path = target.split("#")[0]
    if not path or "://" in path or path.startswith(("mailto:", "/")):
        return None
    resolved = posixpath.normpath(posixpath.join(posixpath.dirname(repo_path), path))
    if (ROOT / resolved).is_dir():
        resolved = posixpath.join(resolved, "README.md")
    return resolved if (ROOT / resolved).is_file() else None


def _targets(repo_path: str) -> list[str]:
    """Repository paths of the existing files that a Markdown file links to."""
    text = (ROOT / repo_path).read_text(encoding="utf-8")
    found = (_resolve(repo_path, target) for _, target, _ in LINK.findall(text))
    return [path for path in found if path is not None]


def on_files(files, config):
    _repo_of.clear()  # `mkdocs serve` keeps this module between rebuilds
    for f in files:
        _repo_of[f.src_uri] = "docs/" + f.src_uri
    todo = [HOME, *SEEDS] + [p for p in _repo_of.values() if p.endswith(".md")]
    seen = set(todo)
    while todo:
        repo_path = todo.pop()
        site = _site_of(repo_path)
        if site not in _repo_of:
            files.append(File.generated(config, site, abs_src_path=str(ROOT / repo_path)))
            _repo_of[site] = repo_path
        if repo_path.endswith(".md"):
            for target in _targets(repo_path):
                if target not in seen:
                    seen.add(target)
                    todo.append(target)
    return files


def on_page_markdown(markdown, page, config, files):
    repo_path = _repo_of.get(page.file.src_uri, "docs/" + page.file.src_uri)
    here = posixpath.dirname(page.file.src_uri)

    def rewrite(match):
        resolved = _resolve(repo_path, match.group(2))
        if resolved is None:
            return match.group(0)
        _, hash_, anchor = match.group(2).partition("#")
        new = posixpath.relpath(_site_of(resolved), here or ".")
        return match.group(1) + new + hash_ + anchor + match.group(3)

    return LINK.sub(rewrite, markdown)
