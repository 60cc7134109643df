"""An import-linter contract type for layers that nest: `role_layers` (pyproject.toml, [tool.importlinter]).

import-linter's own `layers` contract refuses layers that contain one another ("Modules overlap"), and
dualtrack's do: the decision core is policies/ *outside* policies/training/, the companion process flight/
outside flight/cli/, the simulator sitl/ outside sitl/harness/ (docs/DESIGN.md, "Layers"). Here each module
belongs to the deepest listed package that holds it, and the rules are checked on every direct import in
the graph (grimp's: imports inside functions count, as they should: a lazy import is still a dependency):

- a module may import modules of its own layer or of layers below it, never above;
- `forbidden_externals = ["LAYER: pkg, pkg"]`: the external packages that LAYER and every layer below it
  may not import (so that no chain of imports can reach them either: each step goes down or sideways, and
  no module at or below LAYER imports them directly).

No import is ignored and no module is exempt: the top layer (the command line) is the roof, the only one
allowed to import every other.
"""

from __future__ import annotations

from importlinter.application import output
from importlinter.domain import fields
from importlinter.domain.contract import Contract, ContractCheck


class RoleLayersContract(Contract):
    type_name = "role_layers"

    layers = fields.ListField(subfield=fields.StringField())  # top to bottom; a package each
    forbidden_externals = fields.ListField(subfield=fields.StringField(), required=False)

    def _layer_of(self, module: str) -> int | None:
        """Index in `layers` of the deepest listed package that holds `module` (None: not ours)."""
        best, best_depth = None, -1
        for i, layer in enumerate(self.layers):  # type: ignore[arg-type]
            if (module == layer or module.startswith(layer + ".")) and layer.count(".") > best_depth:
                best, best_depth = i, layer.count(".")
        return best

    def _externals(self) -> dict[int, set[str]]:
        """layer index -> the external packages forbidden to it (its own rule and those of layers above)."""
        rules: dict[int, set[str]] = {}
        for rule in self.forbidden_externals or []:  # type: ignore[union-attr]
            layer, _, names = str(rule).partition(":")
            if layer.strip() not in self.layers:  # type: ignore[operator]
                raise ValueError(f"forbidden_externals names {layer.strip()!r}, which is not a layer")
            index = list(self.layers).index(layer.strip())  # type: ignore[arg-type]
            rules[index] = {n.strip() for n in names.split(",") if n.strip()}
        out: dict[int, set[str]] = {}
        inherited: set[str] = set()
        for i in range(len(self.layers)):  # type: ignore[arg-type]
            inherited = inherited | rules.get(i, set())
            out[i] = set(inherited)
        return out

    def check(self, graph, verbose: bool) -> ContractCheck:
        for layer in self.layers:  # type: ignore[union-attr]
            if layer not in graph.modules:
                raise ValueError(f"layer {layer!r} is not a module of the graph")
        externals = self._externals()
        upward, external = [], []
        for importer in sorted(graph.modules):
            low = self._layer_of(importer)
            if low is None:
                continue
            for imported in sorted(graph.find_modules_directly_imported_by(importer)):
                high = self._layer_of(imported)
                if high is not None and high < low:
                    upward.append((importer, imported, self.layers[low], self.layers[high]))  # type: ignore[index]
                elif high is None and imported.split(".")[0] in externals[low]:
                    external.append((importer, imported, self.layers[low], imported.split(".")[0]))  # type: ignore[index]
        lines = {
            (a, b): [d["line_number"] for d in graph.get_import_details(importer=a, imported=b)]
            for a, b, _, _ in upward + external
        }
        return ContractCheck(
            kept=not (upward or external),
            warnings=[],
            metadata={"upward": upward, "external": external, "lines": lines},
        )

    def render_broken_contract(self, check: ContractCheck) -> None:
        lines = check.metadata["lines"]
        for importer, imported, low, high in check.metadata["upward"]:
            where = ", ".join(f"l.{n}" for n in lines[(importer, imported)])
            output.print_error(f"{importer} ({low}) imports {imported} ({high}, a layer above it): {where}")
        for importer, imported, low, package in check.metadata["external"]:
            where = ", ".join(f"l.{n}" for n in lines[(importer, imported)])
            output.print_error(f"{importer} ({low}) imports {imported}: {package} is forbidden to {low}: {where}")
        output.new_line()
