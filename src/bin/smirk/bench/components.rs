//! Each component's timed call, set up as the pipeline runs it.

use super::*;

/// The encoder on random input: the six parameter groups read back, as the pipeline does.
pub(super) fn encoder(
    req: Request,
    load_networks: &dyn Fn(&std::path::Path, &Device) -> Result<smirk::model::weights::Networks>,
    extra: &mut serde_json::Map<String, Value>,
) -> Result<Samples> {
    let label = req.component.name();
    let device = &req.device;
    let enc = match req.weights {
        Some(Weights::File(p)) => load_networks(&p, device)?.smirk_encoder.ok_or_else(|| {
            SmirkError::Invalid(format!("{}: has no encoder weights", p.display()))
        })?,
        Some(Weights::Random(v)) => {
            let config = match v.as_slice() {
                [] => EncoderConfig::default(),
                [s, e] => EncoderConfig {
                    n_shape: *s,
                    n_exp: *e,
                },
                _ => {
                    return Err(SmirkError::Invalid(format!(
                        "--random for the encoder takes n_shape,n_exp (or nothing), got {} numbers",
                        v.len()
                    )));
                }
            };
            SmirkEncoder::new(config, device)
        }
        None => return Err(need_weights(label)),
    };
    let c = enc.config();
    extra.insert(
        "config".into(),
        json!({"n_shape": c.n_shape, "n_exp": c.n_exp}),
    );
    // What the pipeline runs: BatchNorm folded into the convolutions (unless --unfused).
    let folded = match (req.unfused, req.burn_kernels) {
        (true, _) => None,
        (false, true) => Some(enc.for_inference_burn()),
        (false, false) => Some(enc.for_inference()?),
    };
    extra.insert("batchnorm".into(), json!(batchnorm(req.unfused)));
    extra.insert(
        "kernels".into(),
        json!(folded.as_ref().map_or("burn", |f| f.kernels())),
    );
    let input = uniform(3 * CROP_SIZE * CROP_SIZE, 1);
    measure(label, req.plan, || {
        let x = Tensor::<4>::from_data(
            TensorData::new(input.clone(), [1, 3, CROP_SIZE, CROP_SIZE]),
            device,
        );
        let o = match &folded {
            Some(f) => f.forward(x)?,
            None => enc.forward(x)?,
        };
        // What the pipeline reads back: the six parameter groups.
        for t in [
            o.shape_params,
            o.expression_params,
            o.pose_params,
            o.jaw_params,
            o.eyelid_params,
            o.cam,
        ] {
            host(t)?;
        }
        Ok(vec![])
    })
}

/// The translator on random input, folded and consumed as the pipeline's loader does.
pub(super) fn translator(
    mut req: Request,
    load_networks: &dyn Fn(&std::path::Path, &Device) -> Result<smirk::model::weights::Networks>,
    extra: &mut serde_json::Map<String, Value>,
) -> Result<Samples> {
    let label = req.component.name();
    let device = &req.device;
    let g = translator_weights(req.weights.take(), label, load_networks, device)?;
    let c = g.config();
    extra.insert(
        "config".into(),
        json!({"in": c.in_channels, "out": c.out_channels, "F": c.init_features, "R": c.res_blocks}),
    );
    // What the pipeline runs: BatchNorm folded into the convolutions (unless --unfused),
    // the translator consumed as the pipeline's loader does (peak memory as there).
    enum Run {
        Folded(InferenceTranslator),
        Plain(Box<Translator>),
    }
    let run = match (req.unfused, req.burn_kernels) {
        (true, _) => Run::Plain(Box::new(g)),
        (false, true) => Run::Folded(g.for_inference_burn()),
        (false, false) => Run::Folded(g.into_inference()?),
    };
    extra.insert("batchnorm".into(), json!(batchnorm(req.unfused)));
    extra.insert(
        "kernels".into(),
        json!(match &run {
            Run::Folded(f) => f.kernels(),
            Run::Plain(_) => "burn",
        }),
    );
    let input = uniform(c.in_channels * CROP_SIZE * CROP_SIZE, 2);
    let layers = match (&run, req.layers) {
        (Run::Folded(f), true) if f.kernels() == "cpu kernels" => true,
        (_, true) => {
            return Err(SmirkError::Invalid(
                "--layers needs the translator on the CPU kernels (--device cpu, without \
                 --burn-kernels or --unfused)"
                    .into(),
            ));
        }
        (_, false) => false,
    };
    measure(label, req.plan, || {
        let x = Tensor::<4>::from_data(
            TensorData::new(input.clone(), [1, c.in_channels, CROP_SIZE, CROP_SIZE]),
            device,
        );
        let mut stages = vec![];
        let y = match &run {
            Run::Folded(f) if layers => {
                let mut t = Instant::now();
                f.forward_laps(x, &mut |name| {
                    stages.push((name, ms(t)));
                    t = Instant::now();
                })?
            }
            Run::Folded(f) => f.forward(x)?,
            Run::Plain(g) => g.forward(x)?,
        };
        host(y)?;
        Ok(stages)
    })
}

/// The FLAME layer, the CPU render of its mesh, or a landmark fit, for sample parameters.
pub(super) fn flame_or_render(req: Request) -> Result<Samples> {
    let label = req.component.name();
    let device = &req.device;
    let b = read_bundle(req.bundle.as_deref(), label)?;
    let config = match b.networks(device)? {
        Some(n) if n.smirk_encoder.is_some() => {
            let c = n.smirk_encoder.as_ref().map(|e| e.config()).unwrap();
            FlameConfig {
                n_shape: c.n_shape,
                n_exp: c.n_exp,
            }
        }
        _ => b.manifest.flame,
    };
    let flame = smirk::model::flame::Flame::new(&b.flame, &b.assets, config, device)?;
    let params = sample_params(config);
    if req.component == Component::Fit {
        return fit(&flame, &params, req.plan);
    }
    if req.component == Component::Flame {
        measure(label, req.plan, || {
            let out = flame.forward(&params.to_flame(device)?)?;
            host(out.vertices)?;
            host(out.landmarks_mp)?;
            Ok(vec![])
        })
    } else {
        let face = b
            .assets
            .vertex_masks
            .get("face")
            .ok_or_else(|| SmirkError::missing("bundle assets", vec!["face".into()]))?;
        let tris = render::face_region_triangles(flame.faces(), face);
        let vertices = host(flame.forward(&params.to_flame(device)?)?.vertices)?;
        measure(label, req.plan, || {
            let screen = camera::project_vertices(&vertices, params.cam3())?;
            render::render(&screen, &vertices, flame.faces(), &tris, CROP_SIZE)?;
            Ok(vec![])
        })
    }
}

/// [`super::FIT_STEPS`] steps from `params` turned and with another expression to the
/// landmarks of `params` in a 224 crop.
fn fit(
    flame: &smirk::model::flame::Flame,
    params: &FaceParams,
    plan: super::Plan,
) -> Result<Samples> {
    let m = flame.host_landmarks();
    let rest = m.rest(&params.shape, &params.expression)?;
    let v = |x: &[f32]| [x[0] as f64, x[1] as f64, x[2] as f64];
    let skin = m.skinning(&rest, v(&params.pose), v(&params.jaw));
    let lids = [params.eyelid[0] as f64, params.eyelid[1] as f64];
    let targets: Vec<Option<[f32; 2]>> = m
        .landmarks(&rest, &skin, lids)
        .iter()
        .map(|q| {
            let s = camera::project_point(q.map(|x| x as f32), params.cam3());
            Some([0, 1].map(|d| camera::ndc_to_pixel(s[d], CROP_SIZE)))
        })
        .collect();
    let mut start = params.clone();
    start.pose[1] -= 0.2;
    start.expression.iter_mut().for_each(|e| *e *= 0.5);
    let priors = smirk::model::fit::Priors::default();
    measure("fit", plan, || {
        smirk::model::fit::fit_landmarks(
            m,
            &start,
            &targets,
            CROP_SIZE,
            super::FIT_STEPS,
            &priors,
        )?;
        Ok(vec![])
    })
}

/// `reconstruct` (or `edit`) of a photo read as bytes, as the CLI and the npm package do.
pub(super) fn pipeline(
    req: Request,
    extra: &mut serde_json::Map<String, Value>,
) -> Result<Samples> {
    let label = req.component.name();
    let device = &req.device;
    let mut b = read_bundle(req.bundle.as_deref(), label)?;
    let smirk = Smirk::from_bundle_taking_weights(&mut b, device, device)?;
    // As the CLI and the npm package read a photo: its bytes.
    let (bytes, width, height) = match &req.image {
        Some(p) => image_io::decode_rgba8(&smirk::io::fs::read(p)?)?,
        // A mid-grey 256x256 picture: the timings do not depend on the content.
        None => (vec![128; 256 * 256 * 4], 256, 256),
    };
    let photo = Pixels::new(&bytes, width, height)?;
    let bbox = match &req.landmarks {
        Some(_) => None,
        None => Some([
            width as f32 * 0.2,
            height as f32 * 0.2,
            width as f32 * 0.6,
            height as f32 * 0.6,
        ]),
    };
    let hint = FaceHint {
        landmarks: req.landmarks.clone(),
        bbox,
    };
    let mask = MaskOptions::default();
    extra.insert("image".into(), json!([width, height]));
    extra.insert("landmarks".into(), json!(req.landmarks.is_some()));
    match &req.edit {
        None => {
            extra.insert("mode".into(), json!("reconstruct"));
            measure(label, req.plan, || {
                let rec = smirk.reconstruct(photo, &hint, mask)?;
                Ok(rec.timings.stages)
            })
        }
        Some(edits) => {
            if !smirk.has_translator() {
                return Err(SmirkError::Invalid(
                    "--edit needs a bundle with translator weights".into(),
                ));
            }
            let rec = smirk.reconstruct(photo, &hint, mask)?;
            let mut params = rec.params.clone();
            params.apply_edits(edits)?;
            extra.insert("mode".into(), json!("edit"));
            extra.insert("edit".into(), json!(edits));
            measure(label, req.plan, || {
                Ok(smirk.edit(&rec, &params, mask)?.timings.stages)
            })
        }
    }
}

/// The translator to time: from `--checkpoint` (a checkpoint or a bundle) or `--random` sizes.
fn translator_weights(
    weights: Option<Weights>,
    label: &str,
    load_networks: &dyn Fn(&std::path::Path, &Device) -> Result<smirk::model::weights::Networks>,
    device: &Device,
) -> Result<Translator> {
    Ok(match weights {
        Some(Weights::File(p)) => load_networks(&p, device)?.smirk_generator.ok_or_else(|| {
            SmirkError::Invalid(format!("{}: has no translator weights", p.display()))
        })?,
        Some(Weights::Random(v)) => {
            let [i, o, f, r] = <[usize; 4]>::try_from(v.as_slice()).map_err(|_| {
                SmirkError::Invalid(format!(
                    "--random for the translator takes in,out,F,R (e.g. 6,3,32,5), got {} numbers",
                    v.len()
                ))
            })?;
            if i == 0 || o == 0 || f == 0 {
                return Err(SmirkError::Invalid(
                    "--random: in, out and F must be positive".into(),
                ));
            }
            Translator::new(
                TranslatorConfig {
                    in_channels: i,
                    out_channels: o,
                    init_features: f,
                    res_blocks: r,
                },
                device,
            )
        }
        None => return Err(need_weights(label)),
    })
}
