// MathJax for the docstrings' LaTeX (pymdownx.arithmatex, generic mode: \( \) and \[ \])
// and for the notebooks' Markdown cells ($ $ and $$ $$); code blocks are never typeset.
window.MathJax = {
  tex: {
    inlineMath: [["\\(", "\\)"], ["$", "$"]],
    displayMath: [["\\[", "\\]"], ["$$", "$$"]],
    processEscapes: true,
    processEnvironments: true,
  },
};
