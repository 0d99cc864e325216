//! The HDF5 files of a run and the XDMF that describes them to ParaView:
//! mesh fields (cell-centred, with the statistics model's fields) and
//! particle snapshots.

use ndarray::{ArrayView1, ArrayView2, ArrayView3, ArrayView4};

use super::*;
use crate::parallel::ranges::deal_by_id;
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
pub(crate) struct SnapFile {
    file: hdf5::File,
    /// This process writes what rank 0 alone holds.
    root: bool,
}

impl SnapFile {
    /// Create `path`: alone with HDF5's default driver, on several ranks
    /// through MPI-IO on the decomposition's communicator (every rank calls
    /// this together).
    pub(crate) fn create(path: &Path, cart: Option<&Cart<'_>>) -> Result<SnapFile> {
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

    /// A scalar attribute of the file (every rank with the same value).
    pub(crate) fn attr<T: hdf5::H5Type>(&self, name: &str, v: &T) -> Result<()> {
        self.file
            .new_attr::<T>()
            .create(name)
            .and_then(|a| a.write_scalar(v))
            .map_err(h5err)
    }

    /// A text attribute of the file (every rank with the same value).
    pub(crate) fn attr_text(&self, name: &str, v: &str) -> Result<()> {
        let v: hdf5::types::VarLenUnicode = v.parse().map_err(|_| anyhow!("{name}: not storable as text"))?;
        self.attr(name, &v)
    }

    /// A dataset of `len` bytes and one more (no dataset is empty) that
    /// rank 0 writes from `bytes` (every rank gives the same `len`).
    pub(crate) fn bytes_from_root(&self, name: &str, len: usize, bytes: &[u8]) -> Result<()> {
        let ds = self.dataset::<u8>(name, &[len + 1])?;
        if !self.root {
            return Ok(());
        }
        if bytes.len() != len {
            bail!(
                "{name}: {} bytes where {len} were announced (a defect of the runtime)",
                bytes.len()
            );
        }
        let mut v = Vec::with_capacity(len + 1);
        v.extend_from_slice(bytes);
        v.push(0);
        ds.write_raw(&v).map_err(h5err)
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
    pub(crate) fn cells(&self, name: &str, n: [usize; 3], comps: usize, block: Block, part: &[f64]) -> Result<()> {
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

    /// A mesh dataset of the box's `n` cells ([nz, ny, nx]): this rank
    /// writes its `block` a z-plane at a time, from `line(j, k, out)`,
    /// which appends the block's x-line (j, k).
    pub(crate) fn cells_by_plane(
        &self,
        name: &str,
        n: [usize; 3],
        block: Block,
        line: &dyn Fn(usize, usize, &mut Vec<f64>),
    ) -> Result<()> {
        let ds = self.dataset::<f64>(name, &mesh_shape(n, 1))?;
        let [bx, by, bz] = block.cells;
        let o = block.offset;
        let mut plane = Vec::with_capacity(bx * by);
        for k in 0..bz {
            plane.clear();
            for j in 0..by {
                line(j, k, &mut plane);
            }
            let view = ArrayView3::from_shape((1, by, bx), &plane)
                .map_err(|e| anyhow!("{name}: a plane of {} values for {bx} x {by} cells ({e})", plane.len()))?;
            ds.write_slice(view, (o[2] + k..o[2] + k + 1, o[1]..o[1] + by, ..))
                .map_err(h5err)?;
        }
        Ok(())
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

    /// A particle dataset of `total` rows, `comps` values per row: this
    /// rank writes the rows from `lo` on, `part` row after row.
    pub(crate) fn rows_range<T: hdf5::H5Type>(
        &self,
        name: &str,
        total: usize,
        comps: usize,
        lo: usize,
        part: &[T],
    ) -> Result<()> {
        let ds = match comps {
            1 => self.dataset::<T>(name, &[total])?,
            c => self.dataset::<T>(name, &[total, c])?,
        };
        let n = part.len() / comps;
        if n == total {
            return ds.write_raw(part).map_err(h5err);
        }
        if n == 0 {
            return Ok(());
        }
        let bad = |e: ndarray::ShapeError| anyhow!("{name}: {} values for {n} rows ({e})", part.len());
        match comps {
            1 => ds.write_slice(ArrayView1::from(part), lo..lo + n),
            c => ds.write_slice(ArrayView2::from_shape((n, c), part).map_err(bad)?, (lo..lo + n, ..)),
        }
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

/// A particle snapshot into `path`, every rank of `sim` together: row i
/// holds the particle of id i. On several ranks the particles are dealt
/// out to the ranks by id range first (through the grid's rows and
/// columns), and each rank writes its range of rows whole.
pub(super) fn write_particles_h5(path: &Path, sim: &Simulation, total: usize) -> Result<()> {
    let p = &sim.particles;
    let (_, cart) = sim.snapshot_block();
    // id, then x, u, ω (3 each) and d.
    const W: usize = 11;
    let (lo, recs) = match cart.filter(|c| c.decomp.ranks() > 1) {
        None => (0, None),
        Some(c) => {
            let mut recs = Vec::with_capacity(p.len() * W);
            for i in 0..p.len() {
                recs.push(p.id[i]);
                for c in 0..3 {
                    recs.extend([p.x[c][i].to_bits(), p.u[c][i].to_bits(), p.w[c][i].to_bits()]);
                }
                recs.push(p.d[i].to_bits());
            }
            let (lo, recs) = deal_by_id(Some(c), W, recs, total)
                .map_err(|id| anyhow!("particle id {id} is not below the {total} particles (ids are 0 to n - 1)"))?;
            (lo, Some(recs))
        }
    };
    // This rank's rows in id order: from `lo`, as many as it holds.
    let n = recs.as_ref().map_or(p.len(), |r| r.len() / W);
    let mut pos = vec![0.0; 3 * n];
    let mut vel = vec![0.0; 3 * n];
    let mut omega = vec![0.0; 3 * n];
    let mut id = vec![u64::MAX; n];
    let mut d = vec![0.0; n];
    let mut place = |k: u64, x: [f64; 3], u: [f64; 3], w: [f64; 3], dk: f64| -> Result<()> {
        let r = (k as usize).checked_sub(lo).filter(|&r| r < n && id[r] == u64::MAX);
        let Some(r) = r else {
            bail!("particle id {k} is held twice or is beyond the {total} particles (ids are 0 to n - 1, each once)");
        };
        for c in 0..3 {
            (pos[3 * r + c], vel[3 * r + c], omega[3 * r + c]) = (x[c], u[c], w[c]);
        }
        (id[r], d[r]) = (k, dk);
        Ok(())
    };
    match &recs {
        None => {
            for i in 0..p.len() {
                let a = |v: &[Vec<f64>; 3]| [v[0][i], v[1][i], v[2][i]];
                place(p.id[i], a(&p.x), a(&p.u), a(&p.w), p.d[i])?;
            }
        }
        Some(recs) => {
            for r in recs.chunks_exact(W) {
                let v = |k: usize| f64::from_bits(r[k]);
                place(r[0], [v(1), v(4), v(7)], [v(2), v(5), v(8)], [v(3), v(6), v(9)], v(10))?;
            }
        }
    }
    let file = SnapFile::create(path, cart)?;
    file.attrs(sim)?;
    file.rows_range("position", total, 3, lo, &pos)?;
    file.rows_range("velocity", total, 3, lo, &vel)?;
    file.rows_range("angular_velocity", total, 3, lo, &omega)?;
    file.rows_range("id", total, 1, lo, &id)?;
    file.rows_range("diameter", total, 1, lo, &d)?;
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
