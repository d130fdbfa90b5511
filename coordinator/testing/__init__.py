"""Testing runs with pytest: the plugin (``plugin``, loaded through the ``pytest11`` entry
point) and the assertions on a finished run (``asserts``)."""
