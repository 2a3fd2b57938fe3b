"""The documentation site's own tooling, for `make docs` (stdlib and Pillow only).

    python tools/docs_site.py fetch-mathjax docs/javascripts/vendor/mathjax
    python tools/docs_site.py check build/site [--require-browser] [--allow-host HOST]

`fetch-mathjax` vendors a pinned MathJax from the npm registry (its sha512 checked), so
that the site typesets its maths offline; a second run finds it cached and downloads
nothing. `check` reads every built page: broken internal links and `#fragment`s, missing
or undecodable images, assets loaded from another host; then, where Chromium (or Chrome)
is installed, it loads every page headless from a local server, with every other host
unreachable, and fails on a formula left untypeset, an image that did not load or a
request that left the site.
"""

from __future__ import annotations

import argparse
import base64
import binascii
import concurrent.futures
import functools
import hashlib
import http.server
import io
import json
import os
import posixpath
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
import urllib.request
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

# --- MathJax ---------------------------------------------------------------------------

MATHJAX_VERSION = "3.2.2"
MATHJAX_URL = f"https://registry.npmjs.org/mathjax/-/mathjax-{MATHJAX_VERSION}.tgz"
#: the registry's `dist.integrity` for that tarball, pinned here rather than read from the
#: registry at build time: a tarball swapped on the registry (or a mirror) then fails
MATHJAX_INTEGRITY = (
    "sha512-Bt+SSVU8eBG27zChVewOicYs7Xsdt40qm4+UpHyX7k0/"
    "O9NliPc+x77k1/FEsPsjKPZGJvtRZM1vO+geW0OhGw=="
)
#: what the site loads of the tarball (paths under its `package/`): the combined TeX ->
#: CHTML component, the CHTML fonts it loads relative to its own URL, and the TeX packages
#: it autoloads on first use of their macros (\boldsymbol, \cancel, \color, ...); not the
#: other components, nor the speech engine that only the context menu's explorer loads
MATHJAX_FILES = re.compile(
    r"LICENSE|es5/tex-mml-chtml\.js|es5/output/chtml/fonts/woff-v2/[\w-]+\.woff"
    r"|es5/input/tex/extensions/[\w-]+\.js"
)
#: written last into the destination: its content names what was unpacked (a dotfile,
#: which mkdocs does not copy into the site)
MATHJAX_STAMP = ".mathjax-version"


def _mathjax_stamp() -> str:
    return f"mathjax {MATHJAX_VERSION} {MATHJAX_INTEGRITY} {MATHJAX_FILES.pattern}\n"


def fetch_mathjax(dest: Path, url: str = MATHJAX_URL, log: Callable[[str], None] = print) -> bool:
    """Unpack the pinned MathJax into `dest`; False (and no download) where it is there."""
    stamp = dest / MATHJAX_STAMP
    if (
        stamp.is_file()
        and stamp.read_text() == _mathjax_stamp()
        and (dest / "es5/tex-mml-chtml.js").is_file()
    ):
        log(f"fetch-mathjax: MathJax {MATHJAX_VERSION} already in {dest}")
        return False
    start = time.perf_counter()
    with urllib.request.urlopen(url, timeout=120) as response:
        data = response.read()
    algorithm, _, expected = MATHJAX_INTEGRITY.partition("-")
    digest = base64.b64encode(hashlib.new(algorithm, data).digest()).decode()
    if digest != expected:
        raise RuntimeError(f"{url}: {algorithm} {digest}, expected {expected} (pinned)")
    # unpacked next to dest, then renamed: an interrupted run leaves no half copy behind
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".mathjax-", dir=dest.parent))
    try:
        count = 0
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
            for member in tar.getmembers():
                name = member.name.removeprefix("package/")
                if not (member.isfile() and MATHJAX_FILES.fullmatch(name)):
                    continue
                target = tmp / name  # the pattern admits no "..", nor an absolute path
                target.parent.mkdir(parents=True, exist_ok=True)
                source = tar.extractfile(member)
                assert source is not None  # a regular file
                target.write_bytes(source.read())
                count += 1
        if not (tmp / "es5/tex-mml-chtml.js").is_file():
            raise RuntimeError(f"{url}: no es5/tex-mml-chtml.js in the tarball")
        (tmp / MATHJAX_STAMP).write_text(_mathjax_stamp())
        if dest.exists():
            shutil.rmtree(dest)
        tmp.rename(dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    took = time.perf_counter() - start
    log(
        f"fetch-mathjax: MathJax {MATHJAX_VERSION} ({len(data) / 1e6:.1f} MB, {algorithm} "
        f"verified): {count} files -> {dest} in {took:.1f} s"
    )
    return True


# --- the static checks -------------------------------------------------------------------

#: `<link rel>` values whose href the page loads (or connects to) by itself
ASSET_RELS = {
    "stylesheet",
    "preload",
    "modulepreload",
    "prefetch",
    "preconnect",
    "dns-prefetch",
    "icon",
    "shortcut",
    "apple-touch-icon",
    "manifest",
}
#: (tag, attribute) pairs that load an asset, beside <link> and <img>
ASSET_ATTRS = {
    ("script", "src"),
    ("iframe", "src"),
    ("embed", "src"),
    ("object", "data"),
    ("video", "src"),
    ("video", "poster"),
    ("audio", "src"),
    ("source", "src"),
    ("track", "src"),
    ("input", "src"),
}
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".gif", ".webp", ".svg", ".ico", ".bmp", ".avif"}
#: schemes that name no file (data: images are decoded all the same)
NO_FILE_SCHEMES = {"mailto", "tel", "javascript", "data", "blob", "about"}
CSS_URL = re.compile(r"""url\(\s*(['"]?)(.*?)\1\s*\)""", re.S)
CSS_IMPORT = re.compile(r"""@import\s+(['"])(.*?)\1""")
#: a static ES-module import from another host in an inline <script type=module>
JS_IMPORT = re.compile(r"""^\s*import\b[^'"\n]*['"]((?:https?:)?//[^'"]+)['"]""", re.M)
VOID = {
    "area",
    "base",
    "br",
    "col",
    "embed",
    "hr",
    "img",
    "input",
    "link",
    "meta",
    "param",
    "source",
    "track",
    "wbr",
}


def is_external(url: str) -> bool:
    """Whether `url` names another host (a scheme with a host, or protocol-relative)."""
    parts = urlsplit(url.strip())
    return bool(parts.netloc) or parts.scheme in {"http", "https", "ftp", "ws", "wss"}


def srcset_urls(value: str) -> list[str]:
    """The URLs of a `srcset` ("a.png 1x, b.png 2x")."""
    return [c.split()[0] for c in value.split(",") if c.split()]


@dataclass
class Page:
    """What a built page refers to, as its HTML says (before any script runs)."""

    path: str  # relative to the site, posix
    ids: set[str] = field(default_factory=set)
    links: list[str] = field(default_factory=list)  # <a href>, <link rel=next> ...
    assets: list[tuple[str, str]] = field(default_factory=list)  # (what, url)
    images: list[tuple[str, str]] = field(default_factory=list)  # (what, url)
    css: list[str] = field(default_factory=list)  # <style> blocks and style attributes
    modules: list[str] = field(default_factory=list)  # inline <script type=module> code
    formulas: list[str] = field(default_factory=list)  # pymdownx.arithmatex's TeX, in order


class _PageParser(HTMLParser):
    def __init__(self, page: Page) -> None:
        super().__init__(convert_charrefs=True)
        self.page = page
        self._style: list[str] | None = None
        self._module: list[str] | None = None
        self._tex: tuple[str, list[str]] | None = None  # (tag, text) of an arithmatex

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        page = self.page
        if "id" in a:
            page.ids.add(a["id"])
        if tag == "a" and "name" in a:
            page.ids.add(a["name"])
        if "arithmatex" in a.get("class", "").split() and self._tex is None:
            self._tex = (tag, [])
        if "style" in a:
            page.css.append(a["style"])
        if tag in {"a", "area"} and "href" in a:
            page.links.append(a["href"])
        elif tag == "link" and "href" in a:
            rels = set(a.get("rel", "").lower().split())
            if rels & {"icon", "apple-touch-icon"}:  # an image: decoded, as an <img>'s
                page.images.append((f"<link rel={a.get('rel')}>", a["href"]))
            elif rels & ASSET_RELS:
                page.assets.append((f"<link rel={a.get('rel')}>", a["href"]))
            else:
                page.links.append(a["href"])  # next, prev, canonical: pages of the site
        elif tag == "img":
            if "src" in a:
                page.images.append(("<img src>", a["src"]))
            page.images += [("<img srcset>", u) for u in srcset_urls(a.get("srcset", ""))]
        elif tag == "source" and "srcset" in a:
            page.images += [("<source srcset>", u) for u in srcset_urls(a["srcset"])]
        for t, attr in ASSET_ATTRS:
            if tag == t and a.get(attr):
                page.assets.append((f"<{tag} {attr}>", a[attr]))
        if tag == "style":
            self._style = []
        if tag == "script" and a.get("type") == "module" and "src" not in a:
            self._module = []

    def handle_data(self, data: str) -> None:
        for buffer in (self._style, self._module, self._tex and self._tex[1]):
            if buffer is not None:
                buffer.append(data)

    def handle_endtag(self, tag: str) -> None:
        if self._tex is not None and tag == self._tex[0]:  # arithmatex's hold text only
            self.page.formulas.append("".join(self._tex[1]).strip())
            self._tex = None
        if tag == "style" and self._style is not None:
            self.page.css.append("".join(self._style))
            self._style = None
        if tag == "script" and self._module is not None:
            self.page.modules.append("".join(self._module))
            self._module = None


def parse_page(site: Path, path: str) -> Page:
    """Read one built page."""
    page = Page(path)
    parser = _PageParser(page)
    parser.feed((site / path).read_text(encoding="utf-8", errors="replace"))
    parser.close()
    return page


def resolve(base: str, url: str) -> tuple[str, str] | None:
    """`url` (relative to the file `base`) as (file in the site, fragment); None where it
    names no file of the site (another host, mailto:, data:, ...). A target outside the
    site comes back starting with "../"."""
    parts = urlsplit(url.strip())
    if parts.scheme or parts.netloc:
        return None
    path = unquote(parts.path)
    if not path:
        return base, unquote(parts.fragment)
    if path.startswith("/"):  # site-absolute: the site is served from its root here
        target = posixpath.normpath(path.lstrip("/") or ".")
    else:
        target = posixpath.normpath(posixpath.join(posixpath.dirname(base), path))
    if path.endswith("/") or target == ".":
        target = posixpath.join(target, "index.html") if target != "." else "index.html"
    return target, unquote(parts.fragment)


def _exists(site: Path, target: str) -> str | None:
    """The file that the server would send for `target`, or None."""
    if target.startswith("../"):
        return None
    if (site / target).is_file():
        return target
    if (site / target / "index.html").is_file():  # a directory without its slash
        return posixpath.join(target, "index.html")
    return None


def decode_image(data: bytes, name: str) -> str | None:
    """Why `data` is not an image, or None where it decodes (SVG: parses as XML <svg>)."""
    if name.lower().endswith(".svg") or data.lstrip()[:5] in {b"<?xml", b"<svg ", b"<svg>"}:
        try:
            root = ET.fromstring(data)
        except ET.ParseError as e:
            return f"not SVG: {e}"
        return None if root.tag.rsplit("}", 1)[-1] == "svg" else f"not SVG: <{root.tag}>"
    from PIL import Image  # Pillow: a core dependency of fscbf

    try:
        with Image.open(io.BytesIO(data)) as image:
            image.load()  # decodes every pixel: a truncated file fails here
    except Exception as e:  # Pillow raises OSError, SyntaxError, ValueError ... by format
        return f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
    return None


def _data_url(url: str) -> tuple[bytes, str] | None:
    """The bytes and media type of a data: URL, or None where it does not decode."""
    head, sep, body = url.partition(",")
    if not sep:
        return None
    media = head[5:]
    try:
        if media.endswith(";base64"):
            return base64.b64decode(body, validate=False), media[: -len(";base64")]
        return unquote(body).encode(), media
    except (binascii.Error, ValueError):
        return None


@dataclass
class Report:
    """What a check found, and what it counted."""

    problems: list[str] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)

    def count(self, what: str, n: int = 1) -> None:
        self.counts[what] = self.counts.get(what, 0) + n


def static_checks(site: Path, pages: dict[str, Page], report: Report) -> None:
    """Links and fragments, images, external assets: from the HTML and CSS as built."""
    images: dict[str, str | None] = {}  # decoded once, however many pages show them

    def image_problem(target: str) -> str | None:
        if target not in images:
            images[target] = decode_image((site / target).read_bytes(), target)
        return images[target]

    for page in pages.values():
        p = page.path
        for url in page.links:
            report.count("links")
            where = resolve(p, url)
            if where is None:
                continue  # another host (not fetched: the check runs offline), mailto: ...
            target, fragment = where
            found = _exists(site, target)
            if found is None:
                report.problems.append(f"{p}: broken link {url} (no {target} in the site)")
                continue
            if fragment and not fragment.startswith(":~:") and found in pages:
                report.count("fragments")
                if fragment not in pages[found].ids:
                    report.problems.append(
                        f'{p}: broken fragment {url} (no id "{fragment}" in {found})'
                    )
        for what, url in page.assets:
            report.count("assets")
            asset_problem(site, p, what, url, report)
        for what, url in page.images:
            report.count("images")
            if url.startswith("data:"):
                decoded = _data_url(url)
                if decoded is None:
                    why: str | None = "not a data: URL"
                else:
                    why = decode_image(decoded[0], "x.svg" if "svg" in decoded[1] else "")
                if why:
                    report.problems.append(f"{p}: undecodable image {url[:40]}... ({why})")
                continue
            if is_external(url):
                report.problems.append(f"{p}: external asset {what} {url}")
                continue
            where = resolve(p, url)
            if where is None:
                continue
            found = _exists(site, where[0])
            if found is None:
                report.problems.append(f"{p}: missing image {url}")
            elif why := image_problem(found):
                report.problems.append(f"{p}: undecodable image {url} ({why})")
        for css in page.css:
            css_problems(site, p, css, report)
        for code in page.modules:
            for url in JS_IMPORT.findall(code):
                report.problems.append(f"{p}: external asset <script type=module> import {url}")
        report.count("formulas", len(page.formulas))
    for css_file in sorted(site.rglob("*.css")):
        report.count("stylesheets")
        rel = css_file.relative_to(site).as_posix()
        css_problems(site, rel, css_file.read_text(encoding="utf-8", errors="replace"), report)


def css_problems(site: Path, where: str, css: str, report: Report) -> None:
    """@import and url(...) in a stylesheet (`where`: its file, or the page it is in)."""
    urls = [("@import", m.group(2)) for m in CSS_IMPORT.finditer(css)]
    urls += [("url()", m.group(2)) for m in CSS_URL.finditer(css)]
    for what, url in urls:
        url = url.strip()
        if url and not url.startswith(("data:", "#")):
            asset_problem(site, where, what, url, report)


def asset_problem(site: Path, where: str, what: str, url: str, report: Report) -> None:
    """An asset (`what`: its tag or CSS rule) from another host, or a local one missing."""
    if is_external(url):
        report.problems.append(f"{where}: external asset {what} {url}")
        return
    resolved = resolve(where, url)
    if resolved is not None and _exists(site, resolved[0]) is None:
        report.problems.append(f"{where}: missing asset {what} {url}")


# --- the browser -------------------------------------------------------------------------

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

#: appended to every page the local server sends the browser: once the page has loaded
#: and MathJax has typeset it, it writes what the browser fetched into the DOM, which
#: --dump-dom prints (a <script type=application/json>: not part of the visible text)
PROBE = """<script>(() => {
  const report = () => {
    const external = [], failed = [];
    for (const e of performance.getEntriesByType("resource")) {
      if (!e.name.startsWith(location.origin + "/")) external.push([e.initiatorType, e.name]);
      else if (e.responseStatus >= 400) failed.push([e.initiatorType, e.name]);
    }
    const images = [...document.images]
      .filter((i) => i.complete && i.naturalWidth === 0 && i.getAttribute("src"))
      .map((i) => i.getAttribute("src"));
    const out = document.createElement("script");
    out.type = "application/json";
    out.id = "docs-site-probe";
    out.textContent = JSON.stringify({ external, failed, images }).replace(/</g, "\\\\u003c");
    document.body.append(out);
  };
  addEventListener("load", () => {
    const startup = window.MathJax && window.MathJax.startup;
    Promise.resolve(startup && startup.promise).catch(() => {}).then(() => setTimeout(report, 50));
  });
})();</script>"""


def find_browser() -> str | None:
    """Chromium or Chrome: /usr/bin/chromium (Debian's), else the first on PATH."""
    if os.access("/usr/bin/chromium", os.X_OK):
        return "/usr/bin/chromium"
    return next((found for name in BROWSERS if (found := shutil.which(name))), None)


class _Handler(http.server.SimpleHTTPRequestHandler):
    """Serves the site; adds PROBE to its pages; keeps quiet (the check reports)."""

    def do_GET(self) -> None:
        path = Path(self.translate_path(self.path))
        if self.path.split("?")[0].endswith("/"):
            path = path / "index.html"
        if path.suffix != ".html" or not path.is_file():
            super().do_GET()
            return
        body = path.read_bytes()
        end = body.rfind(b"</body>")
        body = body[:end] + PROBE.encode() + body[end:] if end >= 0 else body + PROBE.encode()
        self.send_response(200)
        self.send_header("Content-Type", "text/html; charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: object) -> None:
        pass


def browser_flags(user_data_dir: str, budget_ms: int) -> list[str]:
    """Headless, a fresh profile, no background traffic; every host but this one
    unresolvable, so that a page that needs the network fails here as it would offline."""
    return [
        "--headless",
        "--no-sandbox",  # as root (CI): Chromium's sandbox refuses to start
        "--disable-gpu",
        "--disable-dev-shm-usage",  # containers' /dev/shm is small
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-extensions",
        "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
        f"--user-data-dir={user_data_dir}",
        f"--virtual-time-budget={budget_ms}",
    ]


def load_page(browser: str, url: str, budget_ms: int = 10_000, timeout_s: float = 90) -> str:
    """The DOM of `url` once its scripts have run (virtual time: no real waiting)."""
    # the browser's helpers may still write there as it exits: no error for that
    with tempfile.TemporaryDirectory(prefix="docs-site-", ignore_cleanup_errors=True) as profile:
        done = subprocess.run(
            [browser, *browser_flags(profile, budget_ms), "--dump-dom", url],
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
        )
    if done.returncode != 0 or not done.stdout.strip():
        tail = " | ".join(done.stderr.strip().splitlines()[-3:])
        raise RuntimeError(f"{browser} exited {done.returncode}: {tail}")
    return done.stdout


#: raw TeX in what the reader sees: \( \[ $$, or $...$ (the notebook's Markdown cells)
RAW_TEX = re.compile(r"\\\(|\\\[|\$\$|(?<![\\$])\$[^\s$](?:[^$]*[^\s$\\])?\$")
#: elements whose TeX MathJax typesets (docs/javascripts/mathjax.js): pymdownx.arithmatex's,
#: and the Markdown cells and LaTeX outputs of a notebook (mkdocs-jupyter)
MATH_CLASSES = {"arithmatex", "jp-RenderedMarkdown", "jp-RenderedLatex"}
#: tags whose text MathJax leaves alone (its skipHtmlTags)
SKIP_TAGS = {"script", "noscript", "style", "textarea", "pre", "code", "annotation", "math"}


@dataclass
class Formula:
    """One element with maths in the DOM after MathJax ran."""

    kind: str  # "arithmatex", or a notebook cell's class
    containers: int = 0  # MathJax's <mjx-container>s in it
    text: list[str] = field(default_factory=list)  # its visible text outside them
    errors: list[str] = field(default_factory=list)  # MathJax's <mjx-merror>s

    def raw(self) -> str | None:
        """The raw TeX left in its text, if any."""
        m = RAW_TEX.search(" ".join("".join(self.text).split()))
        return m.group(0) if m else None


class _DomParser(HTMLParser):
    """The typeset DOM: its maths elements, and the probe's report."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.formulas: list[Formula] = []
        self.probe: str | None = None
        self._stack: list[tuple[str, Formula | None, bool]] = []  # (tag, opened, skipped)
        self._current: Formula | None = None
        self._in_container = 0
        self._skip = 0
        self._in_probe = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        if tag == "script" and a.get("id") == "docs-site-probe":
            self._in_probe, self.probe = True, ""
        if tag in VOID:
            return
        opened = None
        classes = set(a.get("class", "").split())
        if self._current is None and classes & MATH_CLASSES:
            opened = self._current = Formula(sorted(classes & MATH_CLASSES)[0])
            self.formulas.append(opened)
        skipped = tag in SKIP_TAGS or tag == "mjx-container"
        if self._current is not None:
            if tag == "mjx-container":
                self._current.containers += 1
            if tag == "mjx-merror":
                self._current.errors.append(a.get("data-mjx-error", "") or "TeX error")
        self._skip += skipped
        self._stack.append((tag, opened, skipped))

    def handle_endtag(self, tag: str) -> None:
        if tag == "script":
            self._in_probe = False
        if not any(t == tag for t, _, _ in self._stack):
            return  # a stray end tag
        while self._stack:
            t, opened, skipped = self._stack.pop()
            self._skip -= skipped
            if opened is not None:
                self._current = None
            if t == tag:
                break

    def handle_data(self, data: str) -> None:
        if self._in_probe and self.probe is not None:
            self.probe += data
        elif self._current is not None and not self._skip:
            self._current.text.append(data)


def _snippet(formula: Formula) -> str:
    return " ".join("".join(formula.text).split())


def _quoted(tex: str) -> str:
    """`tex` in quotes, cut short, a control character shown as \\xNN (a docstring's
    "\\a" in a non-raw string is one, and MathJax fails on it)."""
    tex = tex if len(tex) <= 70 else tex[:67] + "..."
    return '"' + "".join(c if c.isprintable() else f"\\x{ord(c):02x}" for c in tex) + '"'


def dom_problems(
    page: str,
    dom: str,
    report: Report,
    sources: Sequence[str] = (),
    allow_hosts: Iterable[str] = (),
) -> None:
    """What the DOM of `page` after its scripts ran says: maths and fetches. `sources`:
    the page's arithmatex TeX as built (Page.formulas), to name a formula MathJax broke."""
    parser = _DomParser()
    parser.feed(dom)
    parser.close()
    arithmatex = 0
    for f in parser.formulas:
        report.count("formulas typeset", f.containers)
        if f.kind == "arithmatex":
            # the n-th in the DOM is the n-th as built: MathJax adds none, removes none
            tex = sources[arithmatex] if arithmatex < len(sources) else _snippet(f)
            arithmatex += 1
        else:
            tex = _snippet(f)
        tex = _quoted(tex)
        raw = f.raw()
        if f.kind == "arithmatex" and f.containers == 0:
            report.problems.append(f"{page}: untypeset formula {tex}")
        elif raw is not None:
            where = "formula" if f.kind == "arithmatex" else "maths in a notebook cell"
            report.problems.append(f"{page}: untypeset {where} ({raw}) {tex}")
        for error in f.errors:
            report.problems.append(f"{page}: TeX error in formula {tex}: {error}")
    if parser.probe is None:
        report.problems.append(f"{page}: did not finish loading in the browser")
        return
    probe = json.loads(parser.probe)
    allowed = set(allow_hosts)
    for initiator, url in probe["external"]:
        if urlsplit(url).hostname not in allowed and not url.startswith("data:"):
            report.count("external requests")
            report.problems.append(f"{page}: external request in the browser ({initiator}) {url}")
    for initiator, url in probe["failed"]:
        if urlsplit(url).path == "/favicon.ico" and initiator == "other":
            continue  # the browser's own guess, for a page that names no icon
        report.problems.append(f"{page}: not found in the browser ({initiator}) {url}")
    for src in probe["images"]:
        report.problems.append(f"{page}: image failed to load in the browser {src}")


def browser_checks(
    site: Path,
    pages: dict[str, Page],
    browser: str,
    report: Report,
    jobs: int,
    allow_hosts: Iterable[str] = (),
) -> float:
    """Load every page headless from a local server; the seconds it took."""
    handler = functools.partial(_Handler, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    root = f"http://127.0.0.1:{server.server_address[1]}/"
    start = time.perf_counter()
    try:
        with concurrent.futures.ThreadPoolExecutor(jobs) as pool:
            doms = {p: pool.submit(load_page, browser, root + p) for p in pages}
            for p, future in doms.items():
                try:
                    dom = future.result()
                except (RuntimeError, subprocess.TimeoutExpired) as e:
                    report.problems.append(f"{p}: the browser failed: {e}")
                    continue
                report.count("pages loaded")
                dom_problems(p, dom, report, pages[p].formulas, allow_hosts)
    finally:
        server.shutdown()
        server.server_close()
    return time.perf_counter() - start


# --- the command -------------------------------------------------------------------------


def check(
    site: Path,
    browser: str | None = None,
    require_browser: bool = False,
    jobs: int | None = None,
    allow_hosts: Iterable[str] = (),
    log: Callable[[str], None] = print,
    no_browser: str = f"none found: {', '.join(BROWSERS)}",
) -> Report:
    """Every check of the site; the browser's where `browser` is given (`no_browser`:
    why not, otherwise)."""
    report = Report()
    paths = sorted(p.relative_to(site).as_posix() for p in site.rglob("*.html"))
    if not paths:
        report.problems.append(f"{site}: no pages (*.html)")
        return report
    pages = {p: parse_page(site, p) for p in paths}
    static_checks(site, pages, report)
    c = report.counts
    log(
        f"docs_site check {site}: {len(pages)} pages, {c.get('links', 0)} links "
        f"({c.get('fragments', 0)} to a #fragment), {c.get('images', 0)} images, "
        f"{c.get('assets', 0)} assets, {c.get('stylesheets', 0)} stylesheets, "
        f"{c.get('formulas', 0)} formulas (static)"
    )
    if browser is None:
        log(
            f"docs_site check: no browser ({no_browser}): ONLY THE STATIC CHECKS RAN; "
            "formulas were not checked to be typeset"
        )
        if require_browser:
            report.problems.append(f"no browser ({no_browser}), and --require-browser")
        return report
    jobs = jobs or min(4, os.cpu_count() or 1)
    took = browser_checks(site, pages, browser, report, jobs, allow_hosts)
    log(
        f"docs_site check: {browser} ({jobs} at a time): {c.get('pages loaded', 0)} pages "
        f"loaded in {took:.1f} s, {c.get('formulas typeset', 0)} formulas typeset, "
        f"{c.get('external requests', 0)} external requests"
    )
    return report


def main(argv: list[str] | None = None) -> int:
    """The command line (module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    fetch = sub.add_parser("fetch-mathjax", help=f"vendor MathJax {MATHJAX_VERSION} into DEST")
    fetch.add_argument("dest", type=Path)
    fetch.add_argument("--url", default=MATHJAX_URL, help="the tarball (a mirror: same sha512)")
    run = sub.add_parser("check", help="check the built site SITE")
    run.add_argument("site", type=Path)
    run.add_argument(
        "--require-browser",
        action="store_true",
        # CI sets it through `make docs` (the Makefile passes no flag for it)
        default=os.environ.get("FSCBF_DOCS_REQUIRE_BROWSER", "") not in {"", "0"},
        help="fail without a browser (default: FSCBF_DOCS_REQUIRE_BROWSER=1 in the environment)",
    )
    run.add_argument("--no-browser", action="store_true", help="the static checks only")
    run.add_argument("--browser", help="the browser's executable (default: found on PATH)")
    run.add_argument("--jobs", type=int, help="pages loaded at a time (default: up to 4)")
    run.add_argument(
        "--allow-host",
        action="append",
        default=[],
        metavar="HOST",
        help="a host the pages may send requests to in the browser (repeatable)",
    )
    args = parser.parse_args(argv)
    if args.command == "fetch-mathjax":
        fetch_mathjax(args.dest, args.url)
        return 0
    browser = None if args.no_browser else (args.browser or find_browser())
    report = check(
        args.site,
        browser,
        args.require_browser,
        args.jobs,
        args.allow_host,
        **({"no_browser": "--no-browser"} if args.no_browser else {}),
    )
    for problem in report.problems:  # on stdout, after the summary: one stream, in order
        print(problem)
    if report.problems:
        n = len(report.problems)
        print(f"docs_site check: FAILED, {n} problem{'s' if n != 1 else ''}")
        return 1
    print("docs_site check: OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
