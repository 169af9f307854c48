"""Options shared by several commands, defined once so their names, defaults and help agree."""

from __future__ import annotations

import typer

VIEWS = typer.Option("2", "--views", help="Views fed to the model (the paper uses 2), or auto: as many as "
                     "structure from motion registered, up to what the model and the memory take.")
STRATEGY = typer.Option("auto", "--strategy", help="View sampling: auto (by overlap among the frames SfM registered; uniform without SfM), uniform, sharp or spread.")
MODEL = typer.Option("auto", "--model", help="auto (the official model when its weights are on this machine, "
                     "else the bundled structsplat-lite), a preset name, a checkpoint folder or file, or hf://.")
DEVICE = typer.Option("auto", "--device", help="auto, cpu or cuda.")
DTYPE = typer.Option("auto", "--dtype", help="auto (bf16 on CUDA and on CPUs with native bf16, else fp32), fp32 or bf16.")
LOW_MEMORY = typer.Option(False, "--low-memory", help="Decode one view at a time (about 3 GB less at the "
                          "official size; outputs within about 1e-6 of the default). Always on for bf16 "
                          "on the CPU.")
CAMERAS = typer.Option("auto", "--cameras", help="auto (structure from motion over the input's frames where it "
                       "registers them, the model's cameras elsewhere), sfm (SfM or fail), network (the model's "
                       "predicted cameras), or a camera file or folder: nerfstudio transforms.json, a COLMAP model, or "
                       "a cameras.json.")

TRAJECTORY = typer.Option("interpolate", "--trajectory", help="interpolate, orbit, spiral or wander.")
FRAMES = typer.Option(60, "--frames", help="Fly-through frames.")
FPS = typer.Option(30.0, "--fps", help="Fly-through frames per second.")
SIZE = typer.Option(None, "--size", help="Fly-through size WIDTHxHEIGHT (default: the views' size).")
DEPTH_VIDEO = typer.Option(False, "--depth-video", help="Put colourised depth beside the RGB.")
BACKEND = typer.Option("auto", "--backend", help="Render backend: auto, cpu, torch or gsplat.")

QUIET = typer.Option(False, "--quiet", "-q", help="No progress bars.")
JSON = typer.Option(False, "--json", help="Print a JSON summary on stdout.")
DEBUG = typer.Option(False, "--debug", help="Show tracebacks.")
REFINE = typer.Option("auto", "--refine", help="Optimise the Gaussians on every frame with a camera: auto (the "
                      "bundled lite model's output, 60 steps, where three or more frames have "
                      "cameras; the official model's is kept as the paper has it), off, or a step count.")
REFINE_SECONDS = typer.Option(None, "--refine-seconds", help="Time budget of the refinement in seconds (none "
                              "by default).")
DENSIFY = typer.Option(False, "--densify", help="During refinement, clone and split Gaussians where the frames "
                       "ask for more (3DGS's densification), up to twice the starting count (or --max-gaussians).")
SEEDS = typer.Option(True, "--seeds/--no-seeds", help="Refinement starts a Gaussian at each SfM point that no "
                     "model view sees, so that what only the other frames show can be fitted.")
SH_DEGREE = typer.Option(0, "--sh-degree", min=0, max=3, help="Spherical-harmonic degree the refinement "
                         "optimises (0: one colour per Gaussian).")
