"""Measuring tools over the models, the planners and the experiment's folders.

  report.py        a results folder's figures (results.png, paired.png, example plan, episode
                   GIF) and report.md (`write_figures`, `write_report`; `evaluate.py report`)
  context_eval.py  prediction error against context pushes, the paper's context figure
                   (`evaluate_context`; `evaluate.py context`)
  throughput.py    simulations per plan of each planner (`evaluate.py throughput`)
  flops.py         model FLOPs counted from the jaxprs, the machine's matmul rate
"""
