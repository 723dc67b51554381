"""`octbot report --out DIR`: every experiment in every mode (the paper's and ours) and under plant
variants (robustness), run in worker processes, gathered into one self-contained HTML page
(DIR/report.html) and DIR/report.json.

- plan.py: the runs (experiment × mode × plant variant), the variants' plant overrides, --quick;
- execute.py: running them in parallel, one progress bar, a failed run kept as its error;
- machine.py: the machine, the version and the seed;
- figures.py: the combined plots (all modes' step responses, all modes' |S(f)|);
- html.py: HTML pieces (tables, inlined images) with everything escaped;
- sections.py: one function per section of the page, and the generic one for any experiment
  without its own;
- page.py: the page and report.json from the runs' metrics.json."""
