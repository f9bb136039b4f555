//! The buffer bindings of each kernel file, one table per file: binding `k` is entry `k`.
//! The same table builds the bind group layout and every bind group, and a test checks it
//! against the `@group(0) @binding(k) var<…> name` declarations of the WGSL file.

/// How a kernel uses a binding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    /// `var<uniform>`.
    Uniform,
    /// `var<storage, read>`.
    Read,
    /// `var<storage, read_write>`.
    ReadWrite,
}

/// The bindings of `shaders/evaluate_shot.wgsl`, in binding order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EvalBinding {
    /// `params`: the dispatch's `RoundParams`.
    Params,
    /// `target_mm`: the objective.
    Target,
    /// `constraint_mm`.
    Constraint,
    /// `roi`.
    Roi,
    /// `parents`: the parent surfaces back to back.
    Parents,
    /// `parent_lo`: each parent's lower height bound.
    ParentLo,
    /// `cands`.
    Cands,
    /// `evals`: the results.
    Evals,
    /// `slopes`: the root's slopes, for the incidence loss.
    Slopes,
}

impl EvalBinding {
    /// Every binding, in binding order.
    pub const ALL: [EvalBinding; 9] = [
        EvalBinding::Params,
        EvalBinding::Target,
        EvalBinding::Constraint,
        EvalBinding::Roi,
        EvalBinding::Parents,
        EvalBinding::ParentLo,
        EvalBinding::Cands,
        EvalBinding::Evals,
        EvalBinding::Slopes,
    ];

    /// The WGSL variable name and its access.
    pub fn decl(self) -> (&'static str, Access) {
        use Access::*;
        match self {
            EvalBinding::Params => ("params", Uniform),
            EvalBinding::Target => ("target_mm", Read),
            EvalBinding::Constraint => ("constraint_mm", Read),
            EvalBinding::Roi => ("roi", Read),
            EvalBinding::Parents => ("parents", Read),
            EvalBinding::ParentLo => ("parent_lo", Read),
            EvalBinding::Cands => ("cands", Read),
            EvalBinding::Evals => ("evals", ReadWrite),
            EvalBinding::Slopes => ("slopes", Read),
        }
    }
}

/// The bindings of `shaders/tree.wgsl`, in binding order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TreeBinding {
    /// `tp`: the tree's `TreeParams`.
    Params,
    /// `target_mm`.
    Target,
    /// `constraint_mm`.
    Constraint,
    /// `root`: the root surface.
    Root,
    /// `material`: cells that can hold material above the objective.
    Material,
    /// `tilts`: the tilt pairs within 10° of total tilt.
    Tilts,
    /// `dirs`: beam direction per tilt pair.
    Dirs,
    /// `energies`: (energy, r_max2) per energy value.
    Energies,
    /// `probes`: constraint probe offsets and depth shares.
    Probes,
    /// `nodes`.
    Nodes,
    /// `state`: the tree's counters.
    State,
    /// `wsum`: prefix sums of node weights.
    Wsum,
    /// `slots`: node per slot, then slot per draw.
    Slots,
    /// `slot_lo`: each slot's lower height bound.
    SlotLo,
    /// `paths`: each slot's path from the root.
    Paths,
    /// `surfaces`: each slot's materialised surface.
    Surfaces,
    /// `aim_cum`: each slot's aim distribution.
    AimCum,
    /// `cands`: the round's candidates.
    Cands,
    /// `evals`: their evaluations.
    Evals,
    /// `best_path`: the best node's path, then the node.
    BestPath,
    /// `slopes`: the root's slopes, for the incidence loss.
    Slopes,
}

impl TreeBinding {
    /// Every binding, in binding order.
    pub const ALL: [TreeBinding; 21] = [
        TreeBinding::Params,
        TreeBinding::Target,
        TreeBinding::Constraint,
        TreeBinding::Root,
        TreeBinding::Material,
        TreeBinding::Tilts,
        TreeBinding::Dirs,
        TreeBinding::Energies,
        TreeBinding::Probes,
        TreeBinding::Nodes,
        TreeBinding::State,
        TreeBinding::Wsum,
        TreeBinding::Slots,
        TreeBinding::SlotLo,
        TreeBinding::Paths,
        TreeBinding::Surfaces,
        TreeBinding::AimCum,
        TreeBinding::Cands,
        TreeBinding::Evals,
        TreeBinding::BestPath,
        TreeBinding::Slopes,
    ];

    /// The WGSL variable name and its access.
    pub fn decl(self) -> (&'static str, Access) {
        use Access::*;
        match self {
            TreeBinding::Params => ("tp", Uniform),
            TreeBinding::Target => ("target_mm", Read),
            TreeBinding::Constraint => ("constraint_mm", Read),
            TreeBinding::Root => ("root", Read),
            TreeBinding::Material => ("material", Read),
            TreeBinding::Tilts => ("tilts", Read),
            TreeBinding::Dirs => ("dirs", Read),
            TreeBinding::Energies => ("energies", Read),
            TreeBinding::Probes => ("probes", Read),
            TreeBinding::Nodes => ("nodes", ReadWrite),
            TreeBinding::State => ("state", ReadWrite),
            TreeBinding::Wsum => ("wsum", ReadWrite),
            TreeBinding::Slots => ("slots", ReadWrite),
            TreeBinding::SlotLo => ("slot_lo", ReadWrite),
            TreeBinding::Paths => ("paths", ReadWrite),
            TreeBinding::Surfaces => ("surfaces", ReadWrite),
            TreeBinding::AimCum => ("aim_cum", ReadWrite),
            TreeBinding::Cands => ("cands", ReadWrite),
            TreeBinding::Evals => ("evals", Read),
            TreeBinding::BestPath => ("best_path", ReadWrite),
            TreeBinding::Slopes => ("slopes", Read),
        }
    }
}

/// Storage buffers a kernel file binds in its one stage (the limit an adapter must meet).
pub fn storage_buffers(decls: &[(&str, Access)]) -> u32 {
    decls.iter().filter(|(_, a)| *a != Access::Uniform).count() as u32
}

/// Storage buffers `tree.wgsl` binds (the most of any kernel file).
pub fn tree_storage_buffers() -> u32 {
    storage_buffers(&TreeBinding::ALL.map(TreeBinding::decl))
}

/// The bind group layout of a table of declarations (binding `k` = entry `k`).
pub fn bind_group_layout(device: &wgpu::Device, label: &str, decls: &[(&str, Access)]) -> wgpu::BindGroupLayout {
    let entries: Vec<wgpu::BindGroupLayoutEntry> = decls
        .iter()
        .enumerate()
        .map(|(k, (_, access))| wgpu::BindGroupLayoutEntry {
            binding: k as u32,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: match access {
                    Access::Uniform => wgpu::BufferBindingType::Uniform,
                    Access::Read => wgpu::BufferBindingType::Storage { read_only: true },
                    Access::ReadWrite => wgpu::BufferBindingType::Storage { read_only: false },
                },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        })
        .collect();
    device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some(label),
        entries: &entries,
    })
}

/// A bind group binding `buffers[k]` at binding `k`.
pub fn bind_group(
    device: &wgpu::Device,
    label: &str,
    layout: &wgpu::BindGroupLayout,
    buffers: &[&wgpu::Buffer],
) -> wgpu::BindGroup {
    let entries: Vec<wgpu::BindGroupEntry> = buffers
        .iter()
        .enumerate()
        .map(|(k, b)| wgpu::BindGroupEntry {
            binding: k as u32,
            resource: b.as_entire_binding(),
        })
        .collect();
    device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some(label),
        layout,
        entries: &entries,
    })
}

/// A compute pipeline for `entry` of `module` under `layout`.
pub fn pipeline(
    device: &wgpu::Device,
    module: &wgpu::ShaderModule,
    layout: &wgpu::BindGroupLayout,
    entry: &str,
) -> wgpu::ComputePipeline {
    let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(entry),
        bind_group_layouts: &[Some(layout)],
        immediate_size: 0,
    });
    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(entry),
        layout: Some(&pl),
        module,
        entry_point: Some(entry),
        compilation_options: Default::default(),
        cache: None,
    })
}

/// The `@group(0) @binding(k) var<…> name` declarations of WGSL `source`, in binding
/// order: `(k, name, access)`.
pub fn wgsl_bindings(source: &str) -> Vec<(u32, String, Access)> {
    let mut out = Vec::new();
    for line in source.lines() {
        let line = line.trim();
        let Some(rest) = line.strip_prefix("@group(0) @binding(") else {
            continue;
        };
        let Some((k, rest)) = rest.split_once(')') else {
            continue;
        };
        let Ok(k) = k.parse::<u32>() else { continue };
        let Some(decl) = rest.trim().strip_prefix("var<") else {
            continue;
        };
        let Some((kind, rest)) = decl.split_once('>') else {
            continue;
        };
        let name = rest.trim().split(':').next().unwrap_or("").trim().to_string();
        let access = match kind.replace(' ', "").as_str() {
            "uniform" => Access::Uniform,
            "storage,read" => Access::Read,
            "storage,read_write" => Access::ReadWrite,
            _ => continue,
        };
        out.push((k, name, access));
    }
    out.sort_by_key(|b| b.0);
    out
}

/// A storage buffer of at least `bytes` (rounded up to 16) with `extra` usages.
pub fn storage(device: &wgpu::Device, label: &str, bytes: u64, extra: wgpu::BufferUsages) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes.max(16).next_multiple_of(16),
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | extra,
        mapped_at_creation: false,
    })
}

/// A uniform buffer of `bytes`.
pub fn uniform(device: &wgpu::Device, label: &str, bytes: usize) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes as u64,
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

/// A buffer the host maps to read results back.
pub fn readback(device: &wgpu::Device, label: &str, bytes: u64) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes.max(16).next_multiple_of(16),
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

/// Workgroups (x, y) for `n` invocations of a 64-wide kernel that computes its index as
/// `gid.x + gid.y * num_workgroups.x * 64` (x is capped at the 65 535 limit).
pub fn dispatch_grid(n: u32) -> (u32, u32) {
    let groups = n.div_ceil(64).max(1);
    let gx = groups.min(65_535);
    (gx, groups.div_ceil(gx))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::gpu::KernelFile;

    fn check(file: KernelFile, table: &[(&str, Access)]) {
        let found = wgsl_bindings(&file.source());
        let want: Vec<(u32, String, Access)> = table
            .iter()
            .enumerate()
            .map(|(k, (n, a))| (k as u32, n.to_string(), *a))
            .collect();
        assert_eq!(
            found, want,
            "{file:?}: the binding table and the WGSL declarations differ"
        );
    }

    #[test]
    fn binding_tables_match_the_wgsl_declarations() {
        check(KernelFile::EvaluateShot, &EvalBinding::ALL.map(EvalBinding::decl));
        check(KernelFile::Tree, &TreeBinding::ALL.map(TreeBinding::decl));
        assert_eq!(tree_storage_buffers(), 20);
    }

    #[test]
    fn wgsl_sentinels_are_the_rust_constants() {
        let src = KernelFile::Tree.source();
        let value = |name: &str| -> f32 {
            let line = src
                .lines()
                .find(|l| l.trim_start().starts_with(&format!("const {name}: f32 =")))
                .unwrap_or_else(|| panic!("no `const {name}: f32` in the WGSL"));
            line.split('=')
                .nth(1)
                .unwrap()
                .trim()
                .trim_end_matches(';')
                .parse()
                .unwrap()
        };
        assert_eq!(value("Z_NONE"), crate::model::kernels::Z_NONE);
        assert_eq!(value("NO_CONSTRAINT_MM"), crate::model::kernels::NO_CONSTRAINT_MM);
        assert_eq!(value("NO_DEPTH_CAP_MM"), crate::model::kernels::NO_DEPTH_CAP_MM);
        assert_eq!(value("LN2"), crate::model::kernel_math::LN2);
        assert_eq!(value("LOG2E"), crate::model::kernel_math::LOG2E);
        assert_eq!(value("EXP2_LIMIT"), crate::model::kernel_math::EXP2_LIMIT);
        assert_eq!(value("WIDTH_LN_MIN"), crate::model::lti::WIDTH_LN_MIN);
        let eval_src = KernelFile::EvaluateShot.source();
        let int_in = |src: &str, name: &str| -> usize {
            let line = src
                .lines()
                .find(|l| l.trim_start().starts_with(&format!("const {name}: u32 =")))
                .unwrap_or_else(|| panic!("no `const {name}: u32` in the WGSL"));
            line.split('=')
                .nth(1)
                .unwrap()
                .trim()
                .trim_end_matches(';')
                .trim_end_matches('u')
                .parse()
                .unwrap()
        };
        let int = |name: &str| int_in(&src, name);
        assert_eq!(int("MAX_DEPTH"), crate::plan::tree::MAX_DEPTH);
        assert_eq!(int("WG"), crate::plan::tree::WG);
        assert_eq!(int_in(&eval_src, "FIRST_SAMPLES"), crate::plan::tree::FIRST_SAMPLES);
    }
}
