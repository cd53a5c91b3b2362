"""What the scripts that write a simulator's drivers as torchstack driver types share (make_highway_drivers.py,
make_sumo_drivers.py): each driver's stage utility ``[S, 6, 6]`` as a .npy file in ``configs/NAME/`` and a config
``configs/NAME.toml`` that names them as its driver types (SPEC 11: drivers given by their own utility)."""
import os

import numpy as np


def write_driver_types(root: str, name: str, header: str, drivers, utility, dtype: str = "float64") -> None:
    """``drivers``: ``(kind, type name, start)`` each; ``utility(kind)``: its stage utility (a tensor). Writes
    ``root/configs/name/KIND.npy`` for each (as ``dtype``) and ``root/configs/name.toml`` (``header``, then the driver
    types)."""
    folder = os.path.join(root, "configs", name)
    os.makedirs(folder, exist_ok=True)
    lines = [header]
    for kind, type_name, start in drivers:
        table = utility(kind).numpy().astype(dtype)
        path = os.path.join(folder, f"{kind}.npy")
        np.save(path, table)
        lines.append(f'\n[[driver_types]]\nname = "{type_name}"\nutility = "{name}/{kind}.npy"\n'
                     f"start = {list(start)}\n")
        print(f"{kind}: {path} (utility in [{table.min():.2f}, {table.max():.2f}])")
    with open(os.path.join(root, "configs", f"{name}.toml"), "w") as f:
        f.write("".join(lines))
    print(os.path.join(root, "configs", f"{name}.toml"))
