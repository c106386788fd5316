"""The paper's comparison (`khepera-rhc compare`), in four parts, each importing only those above it:
`paper` (Tables I-V as data), `runner` (the simulated runs), `claims` (the paper's claims checked),
`render` (the tables for the terminal and as Markdown). The command itself is khepera_rhc.compare."""
