"""The dataset pipeline: ``build`` (train the population, roll it out into shards, write the
manifest), its output directory rules (``outdir``), the HTML report (``report``) and the
figures shared by the report and the ``maps`` command (``plot``)."""
