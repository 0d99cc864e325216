//! Building a simulation: the models, the particles, the initial coupling fields, forces and Δt.

use super::*;

/// Format a model-creation error with the case file's location.
pub(super) fn creation_error(case: &Case, table: &ModelTable, e: CreateError) -> anyhow::Error {
    match e {
        CreateError::Unknown(msg) => anyhow!(CaseError(format!(
            "{}: {}.model: {msg}",
            case.locate(&[&table.section, "model"], Part::Value),
            table.section
        ))),
        CreateError::Plugin { plugin, file, error } => plugin_error(case, table, &plugin, &file, &error),
    }
}

pub(super) fn plugin_error(
    case: &Case,
    table: &ModelTable,
    plugin: &str,
    file: &std::path::Path,
    e: &PluginError,
) -> anyhow::Error {
    let (loc, what) = match e.key.as_ref().into_option() {
        Some(k) => (
            case.locate(
                &[&table.section, k.as_str()],
                // An unknown key is about the key, anything else about its value.
                if e.message.starts_with("unknown field") {
                    Part::Key
                } else {
                    Part::Value
                },
            ),
            format!("{}.{}", table.section, k),
        ),
        None => (case.locate(&[&table.section], Part::Key), table.section.clone()),
    };
    anyhow!(CaseError(format!(
        "{loc}: {what}: {} (model '{}' of plugin '{plugin}', {})",
        e.message,
        table.model,
        file.display()
    )))
}

/// What the model of table `t` is built from: its configuration text, the
/// scene, the case's domain and the host.
pub fn model_setup<'a>(case: &Case, t: &'a ModelTable, host: HostV2) -> ModelSetupV3<'a> {
    ModelSetupV3 {
        config: t.config_text.as_str().into(),
        scene: case.scene,
        domain: case.domain(),
        host,
    }
}

/// Per-particle deposition weights Vp/Vcell.
pub(super) fn deposition_weights(d: &[f64], vcell: f64) -> Vec<f64> {
    d.iter()
        .map(|d| std::f64::consts::PI * d * d * d / 6.0 / vcell)
        .collect()
}

impl Simulation {
    /// Build a simulation: create the models through `registry`, place the
    /// particles, evaluate the initial forces and choose Δt.
    pub fn new(case: Case, registry: &Registry, host: HostV2) -> Result<Simulation> {
        Self::new_on(case, registry, host, None)
    }

    /// [`Simulation::new`] for a run to be distributed over `cart`'s
    /// ranks (none: alone). With `[parallel] fluid = "blocks"` and a fluid
    /// that takes a block, the gas is built for this rank's block alone
    /// (never for the whole box), and the initial state's projection,
    /// forces, Δt and monitors are formed once the particles are
    /// distributed ([`Simulation::distribute`]). Every rank calls this
    /// together.
    pub fn new_on(
        case: Case,
        registry: &Registry,
        host: HostV2,
        cart: Option<&'static crate::parallel::Cart<'static>>,
    ) -> Result<Simulation> {
        let mut model_configs = Vec::new();
        // Create a model through the registry, with errors located in the
        // case, and record its resolved configuration.
        fn make<'r, T>(
            case: &Case,
            t: &ModelTable,
            host: HostV2,
            configs: &mut Vec<ModelConfig>,
            create: impl FnOnce(&str, &ModelSetupV3<'_>) -> Result<(T, &'r Plugin), CreateError>,
            config: impl FnOnce(&T) -> RResult<abi_stable::std_types::RString, PluginError>,
        ) -> Result<T> {
            let (m, plugin) = create(&t.model, &model_setup(case, t, host)).map_err(|e| creation_error(case, t, e))?;
            let text = rerr(config(&m), &format!("plugin '{}'", plugin.name))?;
            record(configs, t, text);
            Ok(m)
        }
        fn record(configs: &mut Vec<ModelConfig>, t: &ModelTable, text: abi_stable::std_types::RString) {
            configs.push(ModelConfig {
                section: t.section.clone(),
                model: t.model.clone(),
                config: text.into_string(),
            });
        }
        // The gas on this rank's block, if the case asks and every rank's
        // fluid takes one.
        let block_gas = match cart.filter(|_| case.spec.parallel.fluid == Some(crate::case::FluidPlacement::Blocks)) {
            Some(cart) => {
                let fluid_host = crate::host::host_on(host.n_threads, cart);
                super::fluid_blocks::build_on_block(&case, registry, cart, fluid_host)?.map(|f| (f, fluid_host))
            }
            None => None,
        };
        let (fluid, gas_on_block) = match block_gas {
            Some((f, host)) => {
                record(
                    &mut model_configs,
                    &case.fluid,
                    rerr(f.config(), &format!("fluid model '{}'", case.fluid.model))?,
                );
                let gas = super::fluid_blocks::BlockGas {
                    host,
                    restored: None,
                    restored_of_block: false,
                };
                (f, Some(gas))
            }
            None => {
                let f = make(
                    &case,
                    &case.fluid,
                    host,
                    &mut model_configs,
                    |n, s| registry.new_fluid(n, s),
                    |m| m.config(),
                )?;
                (f, None)
            }
        };
        let accepts = rerr(fluid.accepts_exchange(), &format!("fluid model '{}'", case.fluid.model))?;
        if case.spec.coupling.mode == CouplingMode::TwoWay && !accepts {
            bail!(CaseError(format!(
                "{}: coupling.mode: \"two-way\" needs a fluid solver that takes the exchange source; fluid model \"{}\" does not (valid here: \"one-way\")",
                case.locate(&["coupling", "mode"], Part::Value),
                case.fluid.model
            )));
        }
        let drag = match &case.drag {
            Some(t) => Some(make(
                &case,
                t,
                host,
                &mut model_configs,
                |n, s| registry.new_drag(n, s),
                |m| m.config(),
            )?),
            None => None,
        };
        let filter = match &case.filter {
            Some(t) => Some(make(
                &case,
                t,
                host,
                &mut model_configs,
                |n, s| registry.new_filter(n, s),
                |m| m.config(),
            )?),
            None => None,
        };
        let statistics = match &case.statistics {
            Some(t) => Some(make(
                &case,
                t,
                host,
                &mut model_configs,
                |n, s| registry.new_statistics(n, s),
                |m| m.config(),
            )?),
            None => None,
        };
        let fluid_monitor_names: Vec<String> = rerr(fluid.monitor_names(), "fluid")?
            .into_iter()
            .map(|s| s.into_string())
            .collect();
        let collider = match &case.collisions {
            Some(t) => {
                let m = make(
                    &case,
                    t,
                    host,
                    &mut model_configs,
                    |n, s| registry.new_collision(n, s),
                    |m| m.config(),
                )?;
                let p = &case.spec.particles;
                Some(Collider::new(
                    m,
                    case.scene.mesh.origin,
                    case.scene.d_p,
                    p.neighbour_skin
                        .unwrap_or_else(|| crate::collide::skin_for(case.scene.volume_fraction)),
                    p.neighbour_speed_skin.unwrap_or(crate::collide::SPEED_SKIN),
                )?)
            }
            None => None,
        };
        let mesh = case.scene.mesh;
        let mut particles = Particles::initial(&case, collider.is_some()).map_err(|e| {
            anyhow!(CaseError(format!(
                "{}: particles.arrangement: {e}",
                case.locate(&["particles", "arrangement"], Part::Value)
            )))
        })?;
        particles.wrap(&mesh);
        particles.sort_by_cell(&mesh);
        let mut collider = collider;
        if let Some(col) = &mut collider {
            let (count, worst) = col.overlaps(&particles, mesh.lengths());
            if count > 0 {
                bail!(CaseError(format!(
                    "{}: particles: {count} pairs of particles overlap initially (largest overlap {:.3} d_p); colliding particles must start apart",
                    case.locate(&["particles"], Part::Key),
                    worst
                )));
            }
        }
        let n = particles.len();
        let integrator = case.spec.particles.integrator;
        let two_way = case.spec.coupling.mode == CouplingMode::TwoWay;
        let nc = mesh.n_cells();
        let coupling = Coupling {
            two_way,
            alpha_f: vec![1.0; if two_way { nc } else { 0 }],
            alpha_f_prev: vec![1.0; if two_way { nc } else { 0 }],
            dep: vec![0.0; if two_way { 4 * nc } else { 0 }],
            guarded: 0,
            alpha_f_min_seen: 1.0,
            guarded_steps: 0,
            g_mean: [0.0; 3],
            body: [0.0; 3],
            response: (two_way && case.spec.coupling.fluid_response == FluidResponse::Local).then(Response::default),
        };
        let weight = deposition_weights(&particles.d, mesh.spacing.iter().product());
        let d_min = particles.d.iter().cloned().fold(f64::INFINITY, f64::min);
        let mut sim = Simulation {
            domain: case.domain(),
            mesh,
            particles,
            fluid,
            drag,
            filter,
            statistics,
            statistics_samples: 0,
            coupling,
            model_configs,
            // Filled in from the initial state below.
            fluid_monitors: Vec::new(),
            fluid_monitor_names,
            clock: Clock {
                time: 0.0,
                step: 0,
                dt: 0.0,
                n_sub: 1,
                dt_sub: 0.0,
                limit: Limit {
                    dt: f64::INFINITY,
                    name: String::new(),
                },
                dt_source: String::new(),
                motion: (0.0, f64::INFINITY),
                epoch: (0, 0.0),
            },
            timers: Timers::default(),
            host,
            integrator,
            scratch: Scratch {
                uf: zeros3(n),
                alpha_f: vec![1.0; n],
                stress: zeros3(n),
                beta: vec![0.0; n],
                rest: zeros3(n),
                x0: zeros3(0),
                u0: zeros3(0),
                u_start: zeros3(if two_way { n } else { 0 }),
                exch: zeros3(if two_way { n } else { 0 }),
                weight,
                stress_uniform: None,
                uf_nonzero: false,
                fc_imp: zeros3(if two_way { n } else { 0 }),
                mass: Vec::new(),
                inertia: Vec::new(),
                mass_at: 0,
            },
            d_min,
            collider,
            case,
            dist: None,
            gas_on_block,
            restored_keys: None,
            monitors: None,
        };
        if sim.gas_on_block.is_some() {
            // Formed on the blocks once the particles are distributed; the
            // monitors' row 0 then.
            sim.fluid_monitors = vec![f64::NAN; sim.fluid_monitor_names.len()];
            return Ok(sim);
        }
        // The initial volume fraction (no exchange yet), then the initial
        // forces: the limits (and a bad Δt) are known before step 1.
        if two_way {
            sim.project()?;
            sim.coupling.alpha_f_prev.clone_from(&sim.coupling.alpha_f);
            sim.initial_body_force()?;
        }
        sim.interpolate()?;
        sim.forces()?;
        sim.choose_dt(f64::INFINITY)?;
        sim.initial_fluid_monitors()?;
        Ok(sim)
    }

    /// The fluid's monitors of the initial state: the monitor's row 0.
    pub(super) fn initial_fluid_monitors(&mut self) -> Result<()> {
        let m = rerr(self.fluid.monitors(self.clock.dt), "fluid: monitors")?.into_vec();
        if m.len() != self.fluid_monitor_names.len() {
            bail!(
                "fluid model '{}': {} initial monitor values for {} monitor names",
                self.case.fluid.model,
                m.len(),
                self.fluid_monitor_names.len()
            );
        }
        self.fluid_monitors = m;
        Ok(())
    }

    /// Before the first step of a two-way run: with `mixture`, G = ρmix g
    /// is known now, so the particles feel −G/ρp from the first step as the
    /// fluid feels −G/ρf; with `fluid`, a gas that starts with a mean
    /// momentum (which the first step would remove) is refused.
    pub(super) fn initial_body_force(&mut self) -> Result<()> {
        match self.case.body_force {
            BodyForce::Mixture => {
                self.body_force()?;
                let rf = self.case.scene.rho_f;
                self.coupling.g_mean = self.coupling.body.map(|b| -rf * b);
            }
            BodyForce::Fluid => {
                // Each component's sum and largest magnitude.
                let sums = match self.momentum_sums_on_blocks()? {
                    Some(s) => s,
                    None => {
                        let f = self.fluid_fields()?;
                        let m = if f.momentum.is_empty() { f.velocity } else { f.momentum };
                        (!m.is_empty()).then(|| {
                            m.slices()
                                .map(|v| [det_sum(v), v.iter().fold(0.0f64, |a, v| a.max(v.abs()))])
                        })
                    }
                };
                let Some(sums) = sums else {
                    return Ok(());
                };
                let n = self.mesh.n_cells() as f64;
                let mean = sums.map(|s| s[0] / n);
                let scale = sums.iter().fold(0.0f64, |a, s| a.max(s[1]));
                if mean.iter().any(|v| v.abs() > 1e-12 * scale) {
                    bail!(CaseError(format!(
                        "{}: coupling.body_force: \"fluid\" holds the mean fluid momentum at zero, but the initial gas of fluid model '{}' has mean momentum [{:e}, {:e}, {:e}], which the first step would remove; start the gas with zero mean, or use body_force = \"mixture\" or \"none\"",
                        self.case.locate(&["coupling", "body_force"], Part::Value),
                        self.case.fluid.model,
                        mean[0],
                        mean[1],
                        mean[2]
                    )));
                }
            }
            BodyForce::None => {}
        }
        Ok(())
    }
}
