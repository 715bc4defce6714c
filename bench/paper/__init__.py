"""Reproductions of the MGCN paper's tables on this project's models: Table I (`angle_table`), the README's
Human3.6M headline table (`accuracy_table`), Table IV (`cmu_table`) and the Table V ablation (`ablation`).
Each runs from the repository root as `python -m bench.paper.NAME --help`."""
