"""Datasets on disk -> sample dicts (data_pipeline.sample).

* ``native``: our ArrayRecord shards (what the generator writes, what training reads);
* ``cornell``, ``jacquard``, ``yolo_obb``: readers of public grasp formats
  (``yolo_obb`` also exports a native dataset);
* ``sources.make_source(config.data, split)``: the Source for ``config.data.format``;
* ``splits``: the image-id hash split used by the public readers;
* ``common``: decoding and bad-input policies shared by the public readers.
"""
