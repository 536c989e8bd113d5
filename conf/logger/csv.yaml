csv:
  _target_: handpose.callbacks.CSVLogger   # Lightning's, with metrics.csv rewritten atomically (resume keeps the history)
  save_dir: ${paths.output_dir}
  name: csv
