//! The HDF5 files of a run and the XDMF that describes them to ParaView:
//! mesh fields (cell-centred, with the statistics model's fields) and
//! particle snapshots.

use ndarray::{ArrayView1, ArrayView3, ArrayView4};

use super::*;
use crate::parallel::{Block, Cart};

pub(super) fn h5err(e: hdf5::Error) -> anyhow::Error {
    anyhow!("HDF5: {e}")
}

/// A snapshot file: written whole by one process, or by every rank of a
/// distributed run, each its part, into the one file (parallel HDF5,
/// independent transfers). Every dataset is allocated when it is created,
/// as parallel HDF5 allocates it, so that the file's bytes are the same
/// for any number of ranks. Every rank creates the file, its attributes
/// and its datasets together, in the same order.
pub(super) struct SnapFile {
    file: hdf5::File,
    /// This process writes what rank 0 alone holds.
    root: bool,
}

impl SnapFile {
    /// Create `path`: alone with HDF5's default driver, on several ranks
    /// through MPI-IO on the decomposition's communicator (every rank calls
    /// this together).
    pub(super) fn create(path: &Path, cart: Option<&Cart<'_>>) -> Result<SnapFile> {
        let root = cart.is_none_or(|c| c.rank == 0);
        #[cfg(feature = "mpi")]
        if let Some(comm) = cart.and_then(|c| c.raw_comm()) {
            let file = hdf5::File::with_options()
                .with_fapl(|p| p.mpio(comm, None))
                .create(path)
                .map_err(h5err)?;
            return Ok(SnapFile { file, root });
        }
        Ok(SnapFile {
            file: hdf5::File::create(path).map_err(h5err)?,
            root,
        })
    }

    /// The snapshot's time and step.
    pub(super) fn attrs(&self, sim: &Simulation) -> Result<()> {
        attrs(&self.file, sim)
    }

    fn dataset<T: hdf5::H5Type>(&self, name: &str, shape: &[usize]) -> Result<hdf5::Dataset> {
        self.file
            .new_dataset::<T>()
            .shape(shape)
            .alloc_time(Some(hdf5::plist::dataset_create::AllocTime::Early))
            .create(name)
            .map_err(h5err)
    }

    /// A mesh dataset of the box's `n` cells ([nz, ny, nx], and the
    /// components last when `comps` > 1): this rank writes its `block`,
    /// `part` its cells in order (x fastest, components innermost).
    pub(super) fn cells(&self, name: &str, n: [usize; 3], comps: usize, block: Block, part: &[f64]) -> Result<()> {
        let ds = self.dataset::<f64>(name, &mesh_shape(n, comps))?;
        if block.cells == n {
            return ds.write_raw(part).map_err(h5err);
        }
        let [bx, by, bz] = block.cells;
        let o = block.offset;
        let (z, y) = (o[2]..o[2] + bz, o[1]..o[1] + by);
        let bad = |e: ndarray::ShapeError| {
            anyhow!(
                "{name}: a part of {} values for a block of {bx} x {by} x {bz} cells ({e})",
                part.len()
            )
        };
        match comps {
            1 => ds.write_slice(ArrayView3::from_shape((bz, by, bx), part).map_err(bad)?, (z, y, ..)),
            c => ds.write_slice(
                ArrayView4::from_shape((bz, by, bx, c), part).map_err(bad)?,
                (z, y, .., ..),
            ),
        }
        .map_err(h5err)
    }

    /// A mesh dataset that rank 0 writes whole (`whole` there; the other
    /// ranks hold none).
    pub(super) fn cells_from_root(&self, name: &str, n: [usize; 3], comps: usize, whole: Option<&[f64]>) -> Result<()> {
        let ds = self.dataset::<f64>(name, &mesh_shape(n, comps))?;
        match (self.root, whole) {
            (true, Some(w)) => ds.write_raw(w).map_err(h5err),
            (true, None) => bail!("{name}: rank 0 holds none of it (a defect of the runtime)"),
            (false, _) => Ok(()),
        }
    }

    /// A particle dataset of `total` rows in id order, `comps` values per
    /// row: this rank writes the rows of its particles `ids`, their values
    /// `part` row after row.
    pub(super) fn rows<T: hdf5::H5Type + Copy + Default>(
        &self,
        name: &str,
        total: usize,
        comps: usize,
        ids: &[u64],
        part: &[T],
    ) -> Result<()> {
        let shape = match comps {
            1 => vec![total],
            c => vec![total, c],
        };
        let ds = self.dataset::<T>(name, &shape)?;
        if let Some(&id) = ids.iter().find(|&&id| id as usize >= total) {
            bail!("{name}: particle id {id} is not below the {total} particles (ids are 0 to n - 1)");
        }
        if ids.len() == total {
            // All here: the rows in id order, written whole.
            let mut whole = vec![T::default(); total * comps];
            for (r, &id) in ids.iter().enumerate() {
                let id = id as usize;
                whole[id * comps..(id + 1) * comps].copy_from_slice(&part[r * comps..(r + 1) * comps]);
            }
            return ds.write_raw(&whole).map_err(h5err);
        }
        if ids.is_empty() {
            return Ok(());
        }
        // Each value at its (row, component).
        let mut at = ndarray::Array2::<usize>::zeros((ids.len() * comps, shape.len()));
        for (r, &id) in ids.iter().enumerate() {
            for c in 0..comps {
                at[[r * comps + c, 0]] = id as usize;
                if comps > 1 {
                    at[[r * comps + c, 1]] = c;
                }
            }
        }
        ds.write_slice(ArrayView1::from(part), hdf5::Selection::Points(at))
            .map_err(h5err)
    }
}

fn mesh_shape([nx, ny, nz]: [usize; 3], comps: usize) -> Vec<usize> {
    match comps {
        1 => vec![nz, ny, nx],
        c => vec![nz, ny, nx, c],
    }
}

fn attrs(file: &hdf5::File, sim: &Simulation) -> Result<()> {
    file.new_attr::<f64>()
        .create("time")
        .and_then(|a| a.write_scalar(&sim.clock.time))
        .map_err(h5err)?;
    file.new_attr::<u64>()
        .create("step")
        .and_then(|a| a.write_scalar(&sim.clock.step))
        .map_err(h5err)?;
    Ok(())
}

/// What rank 0 alone adds to a field snapshot, from the whole state: the
/// statistics model's fields, and αp and αf of the snapshot's own deposit
/// when the coupling forms none (one-way).
#[derive(Default)]
pub struct RootFields {
    /// The statistics model's fields (name, components, values).
    pub extra: Vec<(String, u32, Vec<f64>)>,
    /// αp by the snapshot's deposit (one-way coupling).
    pub alpha_p: Option<Vec<f64>>,
}

impl RootFields {
    /// Form them from the whole state `sim` (alone, or rank 0 inside
    /// [`Simulation::global`]).
    pub fn of(sim: &Simulation) -> Result<RootFields> {
        Ok(RootFields {
            extra: sim
                .statistics_fields()?
                .into_iter()
                .map(|f| (f.name.to_string(), f.components, f.values.into_vec()))
                .collect(),
            alpha_p: (!sim.coupling.two_way).then(|| deposit_volume_fraction(sim)),
        })
    }
}

/// A field snapshot into `path`, every rank of `sim` together: the
/// cell-centred fluid velocity, αp and αf, and rank 0's `root` fields
/// (whose names and components `extra` gives on every rank).
pub(super) fn write_fields_h5(path: &Path, sim: &Simulation, extra: &[(String, u32)], root: &RootFields) -> Result<()> {
    let n = sim.mesh.cells;
    let part = sim.field_part()?;
    let (_, cart) = sim.snapshot_block();
    let file = SnapFile::create(path, cart)?;
    file.attrs(sim)?;
    file.cells("fluid_velocity", n, 3, part.block, &part.velocity)?;
    match &part.alpha {
        Some([ap, af]) => {
            file.cells("alpha_p", n, 1, part.block, ap)?;
            file.cells("alpha_f", n, 1, part.block, af)?;
        }
        None => {
            let af = root
                .alpha_p
                .as_ref()
                .map(|a| a.iter().map(|v| 1.0 - v).collect::<Vec<f64>>());
            file.cells_from_root("alpha_p", n, 1, root.alpha_p.as_deref())?;
            file.cells_from_root("alpha_f", n, 1, af.as_deref())?;
        }
    }
    for (k, (name, c)) in extra.iter().enumerate() {
        let values = root.extra.get(k).map(|f| f.2.as_slice());
        file.cells_from_root(name, n, *c as usize, values)?;
    }
    Ok(())
}

/// αp at cell centres by trilinear deposition (serial, in particle order:
/// deterministic). For output; the coupling's projection is its own stage.
pub fn deposit_volume_fraction(sim: &Simulation) -> Vec<f64> {
    let mesh = sim.mesh;
    let mut a = vec![0.0; mesh.n_cells()];
    let vcell = mesh.spacing.iter().product::<f64>();
    let p = &sim.particles;
    for i in 0..p.len() {
        let vol = std::f64::consts::PI * p.d[i].powi(3) / 6.0 / vcell;
        let (lo, hi, w) = crate::deposit::centre_stencil(&mesh, [p.x[0][i], p.x[1][i], p.x[2][i]]);
        for (kk, wz) in [(lo[2], 1.0 - w[2]), (hi[2], w[2])] {
            for (jj, wy) in [(lo[1], 1.0 - w[1]), (hi[1], w[1])] {
                for (ii, wx) in [(lo[0], 1.0 - w[0]), (hi[0], w[0])] {
                    a[mesh.index(ii, jj, kk)] += vol * wx * wy * wz;
                }
            }
        }
    }
    a
}

/// A particle snapshot into `path`, every rank of `sim` together: each
/// writes its own particles' rows, in id order, of the `total`.
pub(super) fn write_particles_h5(path: &Path, sim: &Simulation, total: usize) -> Result<()> {
    let p = &sim.particles;
    let n = p.len();
    let mut pos = vec![0.0; 3 * n];
    let mut vel = vec![0.0; 3 * n];
    let mut omega = vec![0.0; 3 * n];
    for i in 0..n {
        for c in 0..3 {
            pos[3 * i + c] = p.x[c][i];
            vel[3 * i + c] = p.u[c][i];
            omega[3 * i + c] = p.w[c][i];
        }
    }
    let (_, cart) = sim.snapshot_block();
    let file = SnapFile::create(path, cart)?;
    file.attrs(sim)?;
    file.rows("position", total, 3, &p.id, &pos)?;
    file.rows("velocity", total, 3, &p.id, &vel)?;
    file.rows("angular_velocity", total, 3, &p.id, &omega)?;
    file.rows("id", total, 1, &p.id, &p.id)?;
    file.rows("diameter", total, 1, &p.id, &p.d)?;
    Ok(())
}

pub(super) fn fields_xdmf(sim: &Simulation, snaps: &[Snap]) -> String {
    let m = sim.mesh;
    let [nx, ny, nz] = m.cells;
    let mut s = String::from(
        "<?xml version=\"1.0\" ?>\n<Xdmf Version=\"3.0\">\n <Domain>\n  <Grid Name=\"fields\" GridType=\"Collection\" CollectionType=\"Temporal\">\n",
    );
    for snap in snaps {
        s += &format!(
            r#"   <Grid Name="mesh" GridType="Uniform">
    <Time Value="{t:e}"/>
    <Topology TopologyType="3DCoRectMesh" Dimensions="{n2} {n1} {n0}"/>
    <Geometry GeometryType="ORIGIN_DXDYDZ">
     <DataItem Name="Origin" Dimensions="3" NumberType="Float" Precision="8" Format="XML">{o2:e} {o1:e} {o0:e}</DataItem>
     <DataItem Name="Spacing" Dimensions="3" NumberType="Float" Precision="8" Format="XML">{d2:e} {d1:e} {d0:e}</DataItem>
    </Geometry>
    <Attribute Name="alpha_p" AttributeType="Scalar" Center="Cell">
     <DataItem Dimensions="{nz} {ny} {nx}" NumberType="Float" Precision="8" Format="HDF">{f}:/alpha_p</DataItem>
    </Attribute>
    <Attribute Name="alpha_f" AttributeType="Scalar" Center="Cell">
     <DataItem Dimensions="{nz} {ny} {nx}" NumberType="Float" Precision="8" Format="HDF">{f}:/alpha_f</DataItem>
    </Attribute>
    <Attribute Name="fluid_velocity" AttributeType="Vector" Center="Cell">
     <DataItem Dimensions="{nz} {ny} {nx} 3" NumberType="Float" Precision="8" Format="HDF">{f}:/fluid_velocity</DataItem>
    </Attribute>
{extra}   </Grid>
"#,
            extra = snap
                .extra
                .iter()
                .map(|(name, c)| {
                    let (kind, dims) = if *c == 1 {
                        ("Scalar", format!("{nz} {ny} {nx}"))
                    } else {
                        ("Vector", format!("{nz} {ny} {nx} {c}"))
                    };
                    format!(
                        "    <Attribute Name=\"{name}\" AttributeType=\"{kind}\" Center=\"Cell\">\n     <DataItem Dimensions=\"{dims}\" NumberType=\"Float\" Precision=\"8\" Format=\"HDF\">{f}:/{name}</DataItem>\n    </Attribute>\n",
                        f = snap.file
                    )
                })
                .collect::<String>(),
            t = snap.time,
            n2 = nz + 1,
            n1 = ny + 1,
            n0 = nx + 1,
            o2 = m.origin[2],
            o1 = m.origin[1],
            o0 = m.origin[0],
            d2 = m.spacing[2],
            d1 = m.spacing[1],
            d0 = m.spacing[0],
            f = snap.file,
        );
    }
    s += "  </Grid>\n </Domain>\n</Xdmf>\n";
    s
}

pub(super) fn particles_xdmf(n: usize, snaps: &[Snap]) -> String {
    let mut s = String::from(
        "<?xml version=\"1.0\" ?>\n<Xdmf Version=\"3.0\">\n <Domain>\n  <Grid Name=\"particles\" GridType=\"Collection\" CollectionType=\"Temporal\">\n",
    );
    for snap in snaps {
        s += &format!(
            r#"   <Grid Name="particles" GridType="Uniform">
    <Time Value="{t:e}"/>
    <Topology TopologyType="Polyvertex" NumberOfElements="{n}" NodesPerElement="1"/>
    <Geometry GeometryType="XYZ">
     <DataItem Dimensions="{n} 3" NumberType="Float" Precision="8" Format="HDF">{f}:/position</DataItem>
    </Geometry>
    <Attribute Name="velocity" AttributeType="Vector" Center="Node">
     <DataItem Dimensions="{n} 3" NumberType="Float" Precision="8" Format="HDF">{f}:/velocity</DataItem>
    </Attribute>
    <Attribute Name="id" AttributeType="Scalar" Center="Node">
     <DataItem Dimensions="{n}" NumberType="UInt" Precision="8" Format="HDF">{f}:/id</DataItem>
    </Attribute>
    <Attribute Name="diameter" AttributeType="Scalar" Center="Node">
     <DataItem Dimensions="{n}" NumberType="Float" Precision="8" Format="HDF">{f}:/diameter</DataItem>
    </Attribute>
   </Grid>
"#,
            t = snap.time,
            f = snap.file,
        );
    }
    s += "  </Grid>\n </Domain>\n</Xdmf>\n";
    s
}
