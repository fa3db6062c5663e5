"""Checks of the built documentation site that `mkdocs build --strict` does not make.

    python .ci/site_check.py SITE_DIR

- every `src` and `href` is non-empty, and every local one names a file of the site
  (an empty `<script src="">` is how the notebook pages once lost MathJax);
- every notebook of notebooks/ has its page, executed: no empty input prompt `[ ]:`,
  outputs present, and a figure wherever the notebook's source draws one;
- the pages that show LaTeX (the notebooks) load MathJax from a non-empty URL.

Exits non-zero with one line per failure.
"""

import html.parser
import pathlib
import re
import sys
import urllib.parse


class _Page(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.links: list[tuple[str, str, str]] = []  # (tag, attribute, value)
        self.scripts: list[str] = []

    def handle_starttag(self, tag, attrs):
        for name, value in attrs:
            if name in ("src", "href"):
                self.links.append((tag, name, value or ""))
        if tag == "script":
            source = dict(attrs).get("src")
            if source is not None:
                self.scripts.append(source)


def _local_target(page: pathlib.Path, site: pathlib.Path, value: str) -> pathlib.Path | None:
    parsed = urllib.parse.urlparse(value)
    if parsed.scheme or parsed.netloc or value.startswith(("#", "mailto:", "data:", "javascript:")):
        return None
    path = urllib.parse.unquote(parsed.path)
    if not path:
        return None
    target = (site / path.lstrip("/")) if path.startswith("/") else (page.parent / path)
    return target / "index.html" if path.endswith("/") or target.is_dir() else target


def main(site: pathlib.Path) -> list[str]:
    failures: list[str] = []
    pages = sorted(site.rglob("*.html"))
    if not pages:
        return [f"{site}: no pages"]
    for page in pages:
        parser = _Page()
        parser.feed(page.read_text(encoding="utf-8"))
        name = page.relative_to(site)
        for tag, attribute, value in parser.links:
            if not value.strip():
                failures.append(f'{name}: <{tag} {attribute}=""> is empty')
                continue
            target = _local_target(page, site, value)
            if target is not None and not target.exists():
                failures.append(f"{name}: <{tag} {attribute}={value!r}> names a file the site does not have")

    for notebook in sorted(pathlib.Path("notebooks").glob("*.ipynb")):
        page = site / "notebooks" / notebook.stem / "index.html"
        if not page.exists():
            failures.append(f"{notebook}: no page {page.relative_to(site)}")
            continue
        text = page.read_text(encoding="utf-8")
        parser = _Page()
        parser.feed(text)
        # The prompt of a cell never run is "In [ ]:" (the spaces may be non-breaking).
        if re.search(r"\[(\s|\xa0|&nbsp;)*\]:", text):
            failures.append(f"{page.relative_to(site)}: a cell was not executed (an empty prompt '[ ]:')")
        if not re.search(r'class="[^"]*jp-OutputArea-output', text):
            failures.append(f"{page.relative_to(site)}: no outputs")
        source = notebook.with_suffix(".py").read_text(encoding="utf-8")
        # A figure is an <img> of PNG data in the page (the theme's own data: URIs are CSS).
        if ("plt." in source or "matplotlib" in source) and not re.search(r'<img[^>]*src="data:image/png', text):
            failures.append(f"{page.relative_to(site)}: its source draws a figure, the page shows none")
        if not any("mathjax" in script.lower() and script.strip() for script in parser.scripts):
            failures.append(f"{page.relative_to(site)}: no MathJax script with a URL (the page's LaTeX stays raw)")
    return failures


if __name__ == "__main__":
    found = main(pathlib.Path(sys.argv[1]))
    for line in found:
        print(f"site_check: {line}", file=sys.stderr)
    if found:
        sys.exit(1)
    print("site_check: every link resolves, every notebook page is executed, with its figures and MathJax")
