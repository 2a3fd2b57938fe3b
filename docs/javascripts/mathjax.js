// MathJax 3's configuration, read by the vendored copy that mkdocs.yml loads after it
// (tools/docs_site.py fetch-mathjax): the maths of the pages and docstrings
// (pymdownx.arithmatex, generic mode: \(...\) and \[...\] in elements of class
// "arithmatex") and of the notebook tutorial (mkdocs-jupyter: its Markdown cells and
// LaTeX outputs keep the notebook's $...$ and $$...$$).
window.MathJax = {
  tex: {
    inlineMath: [["\\(", "\\)"], ["$", "$"]],
    displayMath: [["\\[", "\\]"], ["$$", "$$"]],
    processEscapes: true,
  },
  // only inside these elements: elsewhere a "$" (a shell prompt, a price) is text
  startup: { elements: [".arithmatex", ".jp-RenderedMarkdown", ".jp-RenderedLatex"] },
};
