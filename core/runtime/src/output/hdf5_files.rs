//! The HDF5 files of a run and the XDMF that describes them to ParaView:
//! mesh fields (cell-centred, with the statistics model's fields) and
//! particle snapshots.

use super::*;

/// Every dataset is allocated when it is created, as parallel HDF5
/// allocates it: a file's bytes are then the same however many processes
/// write it.
const EARLY: Option<hdf5::plist::dataset_create::AllocTime> = Some(hdf5::plist::dataset_create::AllocTime::Early);

pub(super) fn h5err(e: hdf5::Error) -> anyhow::Error {
    anyhow!("HDF5: {e}")
}

pub(super) fn attrs(file: &hdf5::File, sim: &Simulation) -> Result<()> {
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

/// Cell-centred fluid velocity (mean of the two faces), the particle
/// volume fraction by trilinear (cloud-in-cell) deposition to cell centres,
/// and the statistics model's fields.
pub(super) fn write_fields_h5(path: &Path, sim: &Simulation, extra: &[mesoflow_abi::FieldV1]) -> Result<()> {
    let mesh = sim.mesh;
    let [nx, ny, nz] = mesh.cells;
    let n = mesh.n_cells();
    let f = sim.fluid_fields()?;
    let mut vel = vec![0.0; 3 * n];
    for c in 0..3 {
        let v = f.velocity.slices()[c];
        if v.is_empty() {
            continue;
        }
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let mut up = [i, j, k];
                    up[c] = (up[c] + 1) % mesh.cells[c];
                    let a = mesh.index(i, j, k);
                    let b = mesh.index(up[0], up[1], up[2]);
                    vel[3 * a + c] = 0.5 * (v[a] + v[b]);
                }
            }
        }
    }
    let (alpha_p, alpha_f) = if sim.coupling.two_way {
        (sim.coupling.alpha_p().to_vec(), sim.coupling.alpha_f.clone())
    } else {
        let a = deposit_volume_fraction(sim);
        let f = a.iter().map(|v| 1.0 - v).collect();
        (a, f)
    };
    let file = hdf5::File::create(path).map_err(h5err)?;
    attrs(&file, sim)?;
    file.new_dataset::<f64>().alloc_time(EARLY)
        .shape([nz, ny, nx, 3])
        .create("fluid_velocity")
        .and_then(|d| d.write_raw(&vel))
        .map_err(h5err)?;
    file.new_dataset::<f64>().alloc_time(EARLY)
        .shape([nz, ny, nx])
        .create("alpha_p")
        .and_then(|d| d.write_raw(&alpha_p))
        .map_err(h5err)?;
    file.new_dataset::<f64>().alloc_time(EARLY)
        .shape([nz, ny, nx])
        .create("alpha_f")
        .and_then(|d| d.write_raw(&alpha_f))
        .map_err(h5err)?;
    for f in extra {
        let ds = if f.components == 1 {
            file.new_dataset::<f64>().alloc_time(EARLY).shape([nz, ny, nx])
        } else {
            file.new_dataset::<f64>().alloc_time(EARLY).shape([nz, ny, nx, f.components as usize])
        };
        ds.create(f.name.as_str())
            .and_then(|d| d.write_raw(f.values.as_slice()))
            .map_err(h5err)?;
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

pub(super) fn write_particles_h5(path: &Path, sim: &Simulation) -> Result<()> {
    let p = &sim.particles;
    let n = p.len();
    let mut pos = vec![0.0; 3 * n];
    let mut vel = vec![0.0; 3 * n];
    let mut omega = vec![0.0; 3 * n];
    let mut id = vec![0; n];
    let mut d = vec![0.0; n];
    // Row r holds the particle of id r, in every snapshot.
    for i in 0..n {
        let r = p.id[i] as usize;
        if r >= n {
            bail!("particle id {r} is not below the {n} particles (ids are 0 to n - 1)");
        }
        for c in 0..3 {
            pos[3 * r + c] = p.x[c][i];
            vel[3 * r + c] = p.u[c][i];
            omega[3 * r + c] = p.w[c][i];
        }
        (id[r], d[r]) = (p.id[i], p.d[i]);
    }
    let file = hdf5::File::create(path).map_err(h5err)?;
    attrs(&file, sim)?;
    file.new_dataset::<f64>().alloc_time(EARLY)
        .shape([n, 3])
        .create("position")
        .and_then(|d| d.write_raw(&pos))
        .map_err(h5err)?;
    file.new_dataset::<f64>().alloc_time(EARLY)
        .shape([n, 3])
        .create("velocity")
        .and_then(|d| d.write_raw(&vel))
        .map_err(h5err)?;
    file.new_dataset::<f64>().alloc_time(EARLY)
        .shape([n, 3])
        .create("angular_velocity")
        .and_then(|d| d.write_raw(&omega))
        .map_err(h5err)?;
    file.new_dataset::<u64>().alloc_time(EARLY)
        .shape([n])
        .create("id")
        .and_then(|ds| ds.write_raw(&id))
        .map_err(h5err)?;
    file.new_dataset::<f64>().alloc_time(EARLY)
        .shape([n])
        .create("diameter")
        .and_then(|ds| ds.write_raw(&d))
        .map_err(h5err)?;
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
