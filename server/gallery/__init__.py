"""The enrolled gallery: identities and their embeddings, durably stored and indexed.

- :mod:`.gallery`: the :class:`~.gallery.Gallery` (a store and one index per model) and
  :func:`~.gallery.open_store`, which picks the store by the gallery URL's scheme;
- :mod:`.store`: the store protocols every backend implements and their shared types;
- :mod:`.sqlite` (``sqlite:///``, one server) and :mod:`.postgres` (``postgresql://``, shared by
  replicas): the backends;
- :mod:`.index`: the exact and HNSW embedding indexes;
- :mod:`.copy`: ``activeface gallery copy``, one store into another.

Nothing is imported here: each importer names the module it needs, so the light ones (the store
types) do not pull in the heavy ones (psycopg, usearch).
"""
