"""Stage nodes: the thin I/O layer between the store and the pure algorithms in stages/.

Each node reads its inputs (manifests and survey paths), calls the algorithm, writes its
files into the temporary folder it is given and returns its figures. Flows only wire them.
"""
