# A rich progress bar instead of tqdm's: callbacks=[default,rich_progress_bar] (pip install 'nebp-lightning[rich]')
rich_progress_bar:
  _target_: lightning.pytorch.callbacks.RichProgressBar
progress_bar: null   # Lightning takes one progress bar
