"""ShapeNetCore as a source of textured models: its folder layouts (v1, v2), its OBJ + MTL files,
Render-for-CNN's view files, and posepipe's own small ShapeNetCore-layout folder.

- :func:`find_models` / :class:`ModelRef`: the models of the 12 classes in a ShapeNetCore folder;
- :func:`load_model`: one model as a :class:`~posepipe.geometry.textured_mesh.TexturedMesh`,
  or one :class:`ModelError` line naming the file;
- :func:`read_views`: a view file of Render-for-CNN (``azimuth elevation theta distance`` a line);
- :func:`write_shapenet_folder`: posepipe's procedural models as a ShapeNetCore v1 folder.
"""

from posepipe.pascal3d.layout import SYNSETS
from posepipe.shapenet.export import shapenet_model_id, write_shapenet_folder
from posepipe.shapenet.layout import ModelRef, View, find_models, load_model, read_views
from posepipe.shapenet.obj import DEFAULT_MAX_FACES, ModelError, read_obj

__all__ = ["DEFAULT_MAX_FACES", "SYNSETS", "ModelError", "ModelRef", "View", "find_models", "load_model",
           "read_obj", "read_views", "shapenet_model_id", "write_shapenet_folder"]
