"""Storage, installed as ``mri3d.db``: the schema and its migrations, the SQLite store (sqlite-utils) and
every SQL statement of mri3d. It stores and returns plain records and numpy arrays, and imports
nothing of the rest of mri3d. The interface is ``store.Store`` (reads) and the ``store.Transaction`` that
``Store.write()`` yields (writes); see the Store docstring for the groups a second backend implements.
"""
