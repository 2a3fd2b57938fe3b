"""The paper's case studies and the demo: scenario data (``scenarios/*.toml``) plus thin
runners over the library."""
