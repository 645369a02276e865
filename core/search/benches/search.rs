//! The search core's own cost per iteration, with a world and a VLA that cost
//! nothing: what the tree, sampling and bookkeeping add on top of the plugins.
//!
//!     cargo bench -p vlaps-search

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use vlaps_plugin_api::ChunkShape;
use vlaps_search::rng::Rng;
use vlaps_search::testing::{ConstantVla, LineWorld, Puct, L2};
use vlaps_search::{
    search, ChunkLibrary, DecisionBudget, Normalization, Policy, RolloutPolicy, SearchParts, SearchSettings, Worlds,
};

fn bench_search(c: &mut Criterion) {
    // The paper's sizes: |Phi| = 2000 chunks of H = 4 steps of 7-D actions, k = 10.
    let shape = ChunkShape { chunk_len: 4, action_dim: 7 };
    let mut rng = Rng::new(0);
    let data: Vec<f32> = (0..2000 * shape.len()).map(|_| rng.next_f64() as f32 * 2.0 - 1.0).collect();
    let library = ChunkLibrary::new(shape, data, Normalization::Identity, "bench".into()).unwrap();
    let (distance, selection) = (L2, Puct);

    let mut group = c.benchmark_group("search");
    for (label, rollout, rollout_steps) in
        [("tree_only", RolloutPolicy::None, 0), ("vla_rollouts_300", RolloutPolicy::Vla, 300)]
    {
        let settings =
            SearchSettings { iterations: 300, rollout, max_rollout_steps: rollout_steps, ..SearchSettings::default() };
        group.throughput(Throughput::Elements(settings.iterations as u64));
        group.bench_with_input(BenchmarkId::new("300_iterations", label), &settings, |b, settings| {
            let mut world = LineWorld::new(None, 7);
            let mut vla = ConstantVla { chunk: vec![0.01; shape.len()], shape, value: None };
            b.iter(|| {
                let mut worlds = Worlds::new(vec![&mut world], Vec::new()).unwrap();
                let mut policy = Policy::new(&mut vla, false).unwrap();
                let parts = SearchParts {
                    worlds: &mut worlds,
                    policy: &mut policy,
                    distance: &distance,
                    selection: &selection,
                    library: &library,
                };
                search(
                    parts,
                    settings,
                    0.0f64.to_le_bytes().to_vec(),
                    None,
                    &mut Rng::new(1),
                    DecisionBudget::default(),
                    false,
                )
                .unwrap()
            })
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = bench_search
}
criterion_main!(benches);
