<?xml version="1.0" encoding="utf-8"?>
<!-- A closed white box lit from the ceiling, seen from inside, holding rough and glossy
     specular objects: rough plastic, rough (frosted) glass and a brushed-metal cube.
     Compares diffrad's BSDF-sampled eye pass with Mitsuba's path tracer on the derived
     scene (--eye-pass diffrad | mitsuba). -->
<scene version="3.0.0">
    <integrator type="path">
        <integer name="max_depth" value="-1"/>
    </integrator>
    <sensor type="perspective" id="camera">
        <float name="fov" value="80"/>
        <transform name="to_world">
            <lookat origin="0, 0, 0.95" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="16"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="128"/>
            <integer name="height" value="128"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>
    <shape type="cube" id="box">
        <boolean name="flip_normals" value="true"/>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.7"/></bsdf>
    </shape>
    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale value="0.3"/>
            <rotate x="1" angle="90"/>
            <translate y="0.99"/>
        </transform>
        <bsdf type="diffuse"/>
        <emitter type="area"><rgb name="radiance" value="10"/></emitter>
    </shape>
    <shape type="sphere" id="plastic">
        <point name="center" x="-0.5" y="-0.6" z="0"/>
        <float name="radius" value="0.3"/>
        <bsdf type="roughplastic"><rgb name="diffuse_reflectance" value="0.4"/></bsdf>
    </shape>
    <shape type="sphere" id="frosted-glass">
        <point name="center" x="0.5" y="-0.6" z="0"/>
        <float name="radius" value="0.3"/>
        <bsdf type="roughdielectric"/>
    </shape>
    <shape type="cube" id="brushed-metal">
        <transform name="to_world">
            <scale value="0.2"/>
            <translate y="-0.2"/>
        </transform>
        <bsdf type="roughconductor"><string name="material" value="none"/></bsdf>
    </shape>
</scene>
