"""tools/docs_site.py, the documentation site's checker and MathJax fetch (`make docs`).

The default tier checks a small synthetic site, statically (no browser, no mkdocs
build), and the browser-side verdicts on DOMs written by hand; the slow tier (`make
test-all`) loads pages in headless Chromium, where one is installed."""

from __future__ import annotations

import importlib.util
import io
import shutil
import sys
from pathlib import Path
from types import ModuleType

import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]


def _load_tool() -> ModuleType:
    """tools/ is no package: the module by its path (registered: dataclasses look it up)."""
    spec = importlib.util.spec_from_file_location("docs_site", ROOT / "tools" / "docs_site.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


ds = _load_tool()


def _png(size: tuple[int, int] = (4, 3)) -> bytes:
    out = io.BytesIO()
    Image.new("RGB", size, (200, 30, 30)).save(out, format="PNG")
    return out.getvalue()


INDEX = """<!doctype html><html><head><title>Home</title>
<link rel="stylesheet" href="css/site.css"><link rel="icon" href="img/plot.png">
<link rel="next" href="page/"></head><body id="top">
<p>See <a href="page/#section">the section</a>, <a href="page/index.html">the page</a>,
<a href="#top">the top</a>, <a href="https://example.com/">elsewhere</a>,
<a href="mailto:a@b.c">mail</a>.</p>
<p>A formula <span class="arithmatex">\\(x^2\\)</span>.</p>
<img src="img/plot.png" alt="plot">
<script src="js/app.js"></script>
</body></html>
"""
PAGE = """<!doctype html><html><head><title>Page</title>
<link rel="stylesheet" href="../css/site.css"></head><body>
<h2 id="section">Section</h2><a href="../">home</a> <a href="../#top">top</a>
<img src="data:image/png;base64,{png}" alt="inline">
</body></html>
"""
CSS = "body { background: url(../img/plot.png) } i { background: url('data:image/svg+xml,<svg/>') }"


@pytest.fixture
def site(tmp_path: Path) -> Path:
    """Two pages, an image (also inline, as a notebook's are), a stylesheet, a script."""
    import base64

    root = tmp_path / "site"
    for folder in ("page", "img", "css", "js"):
        (root / folder).mkdir(parents=True)
    (root / "index.html").write_text(INDEX)
    (root / "page" / "index.html").write_text(PAGE.format(png=base64.b64encode(_png()).decode()))
    (root / "img" / "plot.png").write_bytes(_png())
    (root / "css" / "site.css").write_text(CSS)
    (root / "js" / "app.js").write_text("console.log('hi');\n")
    return root


def _problems(site: Path, **kwargs: object) -> list[str]:
    lines: list[str] = []
    report = ds.check(site, log=lines.append, **kwargs)
    return report.problems


def test_a_sound_site_passes(site: Path) -> None:
    lines: list[str] = []
    report = ds.check(site, log=lines.append)
    assert report.problems == []
    c = report.counts
    assert (c["links"], c["fragments"], c["images"], c["formulas"]) == (8, 3, 3, 1)
    assert "ONLY THE STATIC CHECKS RAN" in lines[-1]


def test_a_missing_image_fails(site: Path) -> None:
    (site / "img" / "plot.png").unlink()
    problems = _problems(site)
    assert "index.html: missing image img/plot.png" in problems
    assert "css/site.css: missing asset url() ../img/plot.png" in problems


def test_a_truncated_image_fails(site: Path) -> None:
    data = (site / "img" / "plot.png").read_bytes()
    (site / "img" / "plot.png").write_bytes(data[: len(data) // 2])
    problems = _problems(site)
    assert any(p.startswith("index.html: undecodable image img/plot.png (") for p in problems)


def test_an_undecodable_inline_image_fails(site: Path) -> None:
    page = site / "page" / "index.html"
    page.write_text(page.read_text().replace("base64,", "base64,AAAA"))
    (problem,) = _problems(site)
    assert problem.startswith("page/index.html: undecodable image data:image/png;base64,AAAA")


def test_a_broken_link_fails(site: Path) -> None:
    index = site / "index.html"
    index.write_text(index.read_text().replace('href="page/index.html"', 'href="pages/"'))
    assert _problems(site) == ["index.html: broken link pages/ (no pages/index.html in the site)"]


def test_a_broken_fragment_fails(site: Path) -> None:
    page = site / "page" / "index.html"
    page.write_text(page.read_text().replace('id="section"', 'id="sections"'))
    assert _problems(site) == [
        'index.html: broken fragment page/#section (no id "section" in page/index.html)'
    ]


def test_an_external_script_fails(site: Path) -> None:
    index = site / "index.html"
    cdn = "https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js"
    index.write_text(index.read_text().replace("</body>", f'<script src="{cdn}"></script></body>'))
    assert _problems(site) == [f"index.html: external asset <script src> {cdn}"]


def test_external_fonts_and_css_imports_fail(site: Path) -> None:
    fonts = "https://fonts.googleapis.com/css?family=Roboto"
    index = site / "index.html"
    index.write_text(
        index.read_text().replace("</head>", f'<link rel="stylesheet" href="{fonts}"></head>')
    )
    (site / "css" / "site.css").write_text(f'@import "{fonts}";\n' + CSS)
    assert _problems(site) == [
        f"index.html: external asset <link rel=stylesheet> {fonts}",
        f"css/site.css: external asset @import {fonts}",
    ]


def test_no_browser_fails_only_where_required(site: Path) -> None:
    assert _problems(site, require_browser=True) == [
        "no browser (none found: chromium, chromium-browser, google-chrome, "
        "google-chrome-stable), and --require-browser"
    ]


def test_the_command_line(
    site: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("FSCBF_DOCS_REQUIRE_BROWSER", raising=False)  # CI's, for make docs
    assert ds.main(["check", str(site), "--no-browser"]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "docs_site check: OK"
    (site / "img" / "plot.png").unlink()
    assert ds.main(["check", str(site), "--no-browser"]) == 1
    out = capsys.readouterr().out.splitlines()
    assert "index.html: missing image img/plot.png" in out
    assert out[-1] == "docs_site check: FAILED, 3 problems"  # the <img>, the icon, the CSS


# --- the browser's verdicts, on DOMs as MathJax leaves them (no browser needed) ---------

TYPESET = '<mjx-container class="MathJax" jax="CHTML"><mjx-math></mjx-math></mjx-container>'


def _dom(body: str, external: str = "[]", images: str = "[]") -> str:
    probe = f'{{"external": {external}, "failed": [], "images": {images}}}'
    return (
        f"<html><body>{body}"
        f'<script type="application/json" id="docs-site-probe">{probe}</script></body></html>'
    )


def _dom_problems(dom: str, **kwargs: object) -> list[str]:
    report = ds.Report()
    ds.dom_problems("p.html", dom, report, **kwargs)
    return report.problems


def test_typeset_maths_passes() -> None:
    body = (
        f'<span class="arithmatex">{TYPESET}</span>'
        f'<div class="jp-RenderedMarkdown"><p>A barrier {TYPESET} costs $5, <code>$x$</code></p>'
        "</div>"
    )
    assert _dom_problems(_dom(body)) == []


def test_untypeset_maths_fails() -> None:
    body = (
        '<span class="arithmatex">\\(x^2\\)</span>'
        '<div class="jp-RenderedMarkdown"><p>A barrier $h(x) \\ge 0$ holds</p></div>'
    )
    assert _dom_problems(_dom(body), sources=[r"\(x^2\)"]) == [
        r'p.html: untypeset formula "\(x^2\)"',
        r'p.html: untypeset maths in a notebook cell ($h(x) \ge 0$) "A barrier $h(x) \ge 0$ holds"',
    ]


def test_a_tex_error_names_the_formula() -> None:
    error = '<mjx-container><mjx-merror data-mjx-error="Math input error">'
    body = f'<span class="arithmatex">{error}</mjx-merror></mjx-container></span>'
    assert _dom_problems(_dom(body), sources=["\\(\approx\\)"]) == [  # "\a": BEL
        r'p.html: TeX error in formula "\(\x07pprox\)": Math input error'
    ]


def test_the_probe_reports_requests_and_images() -> None:
    dom = _dom(
        "",
        external='[["link", "https://fonts.example/a.css"], ["fetch", "https://api.github.com/x"]]',
        images='["img/gone.png"]',
    )
    assert _dom_problems(dom, allow_hosts=["api.github.com"]) == [
        "p.html: external request in the browser (link) https://fonts.example/a.css",
        "p.html: image failed to load in the browser img/gone.png",
    ]
    assert _dom_problems("<html><body></body></html>") == [
        "p.html: did not finish loading in the browser"
    ]


# --- the MathJax fetch ---------------------------------------------------------------


def test_fetch_mathjax_is_cached(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def offline(*args: object, **kwargs: object) -> None:
        raise AssertionError("downloaded again")

    monkeypatch.setattr(ds.urllib.request, "urlopen", offline)
    (tmp_path / ds.MATHJAX_STAMP).write_text(ds._mathjax_stamp())
    (tmp_path / "es5").mkdir()
    (tmp_path / "es5" / "tex-mml-chtml.js").write_text("// MathJax\n")
    assert ds.fetch_mathjax(tmp_path, log=lambda _: None) is False


def test_fetch_mathjax_checks_the_digest(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ds.urllib.request, "urlopen", lambda *a, **k: io.BytesIO(b"not it"))
    with pytest.raises(RuntimeError, match=r"expected .* \(pinned\)"):
        ds.fetch_mathjax(tmp_path / "mathjax", log=lambda _: None)
    assert not (tmp_path / "mathjax").exists()


# --- in a browser (make test-all) ----------------------------------------------------

MATH_PAGE = """<!doctype html><html><head><title>Maths</title></head><body>
<p>A barrier <span class="arithmatex">\\(h(x) \\ge 0\\)</span> and its condition</p>
<div class="arithmatex">\\[\\dot h(x, u) \\ge -\\alpha\\, h(x)\\]</div>
<script src="mathjax.js"></script>
<script src="mathjax/es5/tex-mml-chtml.js"></script>
</body></html>
"""


@pytest.mark.slow
def test_in_a_browser_maths_is_typeset_or_fails(tmp_path: Path) -> None:
    browser = ds.find_browser()
    if browser is None:
        pytest.skip("no chromium (or chrome) installed")
    vendored = ROOT / "docs" / "javascripts" / "vendor" / "mathjax"
    site = tmp_path / "site"
    site.mkdir()
    if (vendored / ds.MATHJAX_STAMP).is_file():
        shutil.copytree(vendored, site / "mathjax")
    else:
        ds.fetch_mathjax(site / "mathjax", log=lambda _: None)  # from the npm registry
    shutil.copy(ROOT / "docs" / "javascripts" / "mathjax.js", site / "mathjax.js")
    (site / "index.html").write_text(MATH_PAGE)
    report = ds.check(site, browser, require_browser=True, jobs=1, log=lambda _: None)
    assert report.problems == []
    assert report.counts["formulas typeset"] == 2

    # without MathJax: the TeX stays as it was written
    mathjax = '<script src="mathjax/es5/tex-mml-chtml.js"></script>'
    (site / "index.html").write_text(MATH_PAGE.replace(mathjax, ""))
    assert ds.check(site, browser, jobs=1, log=lambda _: None).problems == [
        r'index.html: untypeset formula "\(h(x) \ge 0\)"',
        r'index.html: untypeset formula "\[\dot h(x, u) \ge -\alpha\, h(x)\]"',
    ]


def test_docstrings_hold_no_control_characters() -> None:
    r"""A docstring with `\approx` that is not a raw string holds the bell character `\a`,
    which the API pages then show (and MathJax fails on): every docstring of the package
    is free of control characters."""
    import ast

    bad = []
    for f in sorted((ROOT / "src" / "fscbf").rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
                doc = ast.get_docstring(node, clean=False) or ""
                if any(ord(c) < 32 and c not in "\n\t" for c in doc):
                    bad.append(f"{f.relative_to(ROOT)}: {getattr(node, 'name', '<module>')}")
    assert not bad, "docstrings with control characters (use r-strings): " + ", ".join(bad)
